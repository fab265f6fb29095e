"""PPO's action heads for any action spec: Gaussian and categorical maths, mixed specs, the
rollout's action tree, and learning on reach (continuous and mixed).

The discrete path is unchanged (``Actor``, same numbers for the same seed); its learning
tests are in ``test_ppo.py``. Trained runs are shared through a module-scoped fixture.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

import envs_jax
from envs_jax import AutoReset, EpisodeStats
from envs_jax.core import Box, Discrete
from jaxmarl_lab.learners.ppo import PPOConfig, make_train
from jaxmarl_lab.networks.policy import (
    Categorical,
    DiagGaussian,
    SpecActor,
    clip_to_spec,
    entropy,
    log_prob,
    mask_dists,
    mode,
    sample,
)
from jaxmarl_lab.sweep import seed_keys

MIXED = {"move": Box((2,), -1.0, 1.0), "stop": Discrete(3)}
# a budget that learns reach in well under a minute on 2 CPU cores (compilation included)
REACH_PPO = dict(num_envs=64, rollout_len=20, total_steps=60_000, epochs=8, lr=5e-3, gamma=0.9, ent_coef=0.0,
                 log_std_init=-0.5, torso="mlp")


# ============================================================================ distributions
def test_gaussian_log_prob_and_entropy_match_the_closed_form():
    mean = jnp.asarray([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.asarray([-0.7, 0.4])
    x = jnp.asarray([[0.1, 0.5], [-1.0, 3.0]])
    d = DiagGaussian(mean=mean, log_std=log_std)
    std = np.exp(np.asarray(log_std))
    np.testing.assert_allclose(d.log_prob(x), norm.logpdf(x, mean, std).sum(-1), rtol=1e-6)
    np.testing.assert_allclose(d.entropy(), [np.sum(0.5 * np.log(2 * np.pi * np.e * std**2))] * 2, rtol=1e-6)
    np.testing.assert_array_equal(d.mode(), mean)
    draws = jax.vmap(d.sample)(jax.random.split(jax.random.key(0), 20_000))
    np.testing.assert_allclose(draws.mean(0), mean, atol=0.05)
    np.testing.assert_allclose(draws.std(0), np.broadcast_to(std, (2, 2)), rtol=0.03)


def test_categorical_with_a_mask():
    logits = jnp.asarray([[0.5, 1.0, -2.0], [0.0, 0.0, 0.0]])
    d = mask_dists(Categorical.from_logits(logits), jnp.asarray([[True, True, True], [True, False, True]]))
    p = np.exp(np.asarray(logits[0])) / np.exp(np.asarray(logits[0])).sum()
    np.testing.assert_allclose(d.log_prob(jnp.asarray([1, 2])), [np.log(p[1]), np.log(0.5)], rtol=1e-6)
    np.testing.assert_allclose(d.entropy(), [-(p * np.log(p)).sum(), np.log(2)], rtol=1e-6)
    draws = jax.vmap(d.sample)(jax.random.split(jax.random.key(1), 2_000))
    assert (draws[:, 1] != 1).all()  # never an illegal action
    np.testing.assert_array_equal(d.mode(), [1, 0])


def test_mixed_log_prob_and_entropy_are_sums_over_the_leaves():
    g = DiagGaussian(mean=jnp.asarray([[0.1, 0.2], [0.3, -0.4]]), log_std=jnp.asarray([0.0, -1.0]))
    c = Categorical.from_logits(jnp.asarray([[1.0, 0.0, -1.0], [0.0, 2.0, 0.0]]))
    dists = {"move": g, "stop": c}
    acts = {"move": jnp.asarray([[0.0, 0.5], [2.0, -3.0]]), "stop": jnp.asarray([2, 1])}
    np.testing.assert_allclose(log_prob(dists, acts), g.log_prob(acts["move"]) + c.log_prob(acts["stop"]))
    np.testing.assert_allclose(entropy(dists), g.entropy() + c.entropy())
    drawn = sample(dists, jax.random.key(2))
    assert drawn["move"].shape == (2, 2) and drawn["stop"].shape == (2,) and drawn["stop"].dtype == jnp.int32
    greedy = mode(dists)
    np.testing.assert_array_equal(greedy["move"], g.mean)
    np.testing.assert_array_equal(greedy["stop"], [0, 1])
    # a single leaf is scored (and drawn, with the key itself) exactly as on its own
    np.testing.assert_array_equal(log_prob(g, acts["move"]), g.log_prob(acts["move"]))
    np.testing.assert_array_equal(sample(c, jax.random.key(3)), c.sample(jax.random.key(3)))


def test_clip_to_spec_clips_only_box_leaves():
    move = jnp.asarray([[1.5, -0.2], [-3.0, 0.9]])
    out = clip_to_spec(MIXED, {"move": move, "stop": jnp.asarray([2, 0])})
    np.testing.assert_array_equal(out["move"], jnp.asarray([[1.0, move[0, 1]], [-1.0, move[1, 1]]]))
    np.testing.assert_array_equal(out["stop"], [2, 0])


def test_spec_actor_heads_follow_the_spec():
    obs = jax.random.uniform(jax.random.key(0), (5, 3, 4))  # [batch, n, obs]
    net = SpecActor(MIXED, (4,), "mlp", 16, True, log_std_init=-0.5)
    params = net.init(jax.random.key(1), obs)
    out = net.apply(params, obs)
    assert set(out) == {"move", "stop"}
    assert isinstance(out["move"], DiagGaussian) and isinstance(out["stop"], Categorical)
    assert out["move"].mean.shape == (5, 3, 2) and out["stop"].logits.shape == (5, 3, 3)
    np.testing.assert_array_equal(out["move"].log_std, [-0.5, -0.5])  # state-independent
    assert entropy(out).shape == (5, 3)
    single = SpecActor(Box((2,), -1.0, 1.0), (4,), "mlp", 16, True)
    assert isinstance(single.apply(single.init(jax.random.key(1), obs), obs), DiagGaussian)


# ============================================================================ PPO with a mixed spec
def test_rollout_stores_the_unclipped_action_tree_and_masks_the_discrete_leaf():
    env = envs_jax.make("reach", n_agents=(1, 2), n_max=3)
    tr = make_train(PPOConfig(num_envs=8, rollout_len=6, total_steps=48, minibatches=2, log_std_init=0.5), env)
    s = jax.jit(tr.init)(jax.random.key(0))  # one program, not op by op
    _, batch, _ = jax.jit(tr._rollout)(s)
    move, stop = batch.action["move"], batch.action["stop"]
    assert move.shape == (6, 8, 3, 2) and move.dtype == jnp.float32
    assert stop.shape == (6, 8, 3) and stop.dtype == jnp.int32
    assert (np.abs(np.asarray(move)) > 1).any()  # stored as drawn, not clipped
    act = np.asarray(batch.active)
    assert (~act).any() and (np.asarray(stop)[~act] == 1).all()  # inactive slots: only stop (the no-op) is legal
    dist = tr.policy(s.params, batch.obs, batch.mask)
    np.testing.assert_allclose(batch.logp, log_prob(dist, batch.action), rtol=1e-5, atol=1e-5)
    greedy, carry = tr.act(s.params, s.ts, jax.random.key(1), greedy=True)
    assert carry is None and greedy["move"].shape == (8, 3, 2)
    assert (np.abs(np.asarray(greedy["move"])) <= 1).all()


# ============================================================================ learning
@pytest.fixture(scope="module")
def reach_runs():
    """``get(**env_overrides) -> (greedy returns [2 seeds], optimal mean, first return [2])``, cached."""
    cache: dict = {}

    def get(**overrides):
        k = tuple(sorted(overrides.items()))
        if k not in cache:
            env = envs_jax.make("reach", **overrides)
            tr = make_train(PPOConfig(**REACH_PPO), env)
            state, metrics = jax.jit(jax.vmap(tr.train))(seed_keys(2))
            key, episodes = jax.random.key(7), 256
            got = jax.jit(jax.vmap(lambda p: tr.greedy_returns(p, key, episodes)))(state.params)
            # the same episodes as greedy_returns draws: its first resets
            starts, _ = jax.jit(jax.vmap(EpisodeStats(AutoReset(env)).reset))(jax.random.split(key, episodes))
            best = np.asarray(jax.jit(jax.vmap(env.optimal_return))(starts.inner)).mean()  # per-agent means, averaged
            cache[k] = (np.asarray(got).mean(1), float(best), np.asarray(metrics["return"])[:, 0])
        return cache[k]

    return get


def test_ippo_learns_continuous_reach_near_the_optimum(reach_runs):
    got, best, first = reach_runs(continuous_only=True, n_agents=1, n_max=1)
    assert best < -0.8 and (first < 5 * best).all()  # far from the optimum at the start
    assert (got >= 1.08 * best).all(), (got, best)  # within 8% of the optimal return, both seeds
    assert (got <= best + 1e-4).all()


def test_ippo_learns_mixed_reach_near_the_optimum(reach_runs):
    got, best, first = reach_runs(n_agents=(1, 2), n_max=2)
    assert (first < 5 * best).all()
    assert (got >= 1.12 * best).all(), (got, best)  # the stop bit matters little: near the optimum anyway
    assert (got <= best + 1e-4).all()


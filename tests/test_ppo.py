"""PPO (IPPO/MAPPO): GAE by hand, reward mixing, masks, and learning on known optima."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.onpolicy import gae, masked_normalise, mix_rewards
from jaxmarl_lab.learners.ppo import PPOConfig, Rollout, make_train


def test_gae_by_hand_with_a_truncation_and_a_termination():
    # step 1 is truncated (bootstrap from its own last observation, value 2.0, then cut),
    # step 3 terminates (no bootstrap: its next value 9.0 must be ignored)
    r = jnp.ones((4, 1))
    v = jnp.full((4, 1), 0.5)
    nv = jnp.array([[0.5], [2.0], [0.5], [9.0]])
    terminal = jnp.array([[0.0], [0.0], [0.0], [1.0]])
    cut = jnp.array([[0.0], [1.0], [0.0], [1.0]])
    adv, ret = gae(r, v, nv, terminal, cut, gamma=0.9, lam=0.5)
    want = np.array([0.95 + 0.45 * 2.3, 2.3, 0.95 + 0.45 * 0.5, 0.5])
    np.testing.assert_allclose(np.asarray(adv)[:, 0], want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret)[:, 0], want + 0.5, rtol=1e-6)


def test_reward_mixing():
    r = jnp.array([[1.0, 0.0, 3.0]])
    active = jnp.array([[True, True, False]])
    np.testing.assert_allclose(mix_rewards(r, active, 1.0), [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(mix_rewards(r, active, 0.0), [[0.5, 0.5, 0.0]])
    np.testing.assert_allclose(mix_rewards(r, active, 0.5), [[0.75, 0.25, 0.0]])


def test_masked_normalise_ignores_inactive_entries():
    x = jnp.array([1.0, 3.0, 100.0])
    m = jnp.array([True, True, False])
    np.testing.assert_allclose(masked_normalise(x, m), [-1.0, 1.0, 0.0], atol=1e-6)


def _batch(env, n, pad, key):
    """A hand-made minibatch of ``n`` live slots padded with ``pad`` inactive ones."""
    k = jax.random.split(key, 6)
    b = 8
    obs = jax.random.uniform(k[0], (b, n, *env.obs_shape))
    fields = dict(obs=obs, state=None, action=jax.random.randint(k[1], (b, n), 0, env.num_actions),
                  mask=jnp.ones((b, n, env.num_actions), bool), logp=-jax.random.uniform(k[2], (b, n)),
                  value=jax.random.normal(k[3], (b, n)), reward=jax.random.normal(k[4], (b, n)),
                  active=jnp.ones((b, n), bool), adv=jax.random.normal(k[5], (b, n)),
                  ret=jax.random.normal(k[0], (b, n)))
    if pad:
        def grow(name, x):
            if x is None:
                return None
            fill = jnp.zeros((b, pad, *x.shape[2:]), x.dtype)
            if name == "mask":
                fill = fill.at[..., 0].set(True)
            return jnp.concatenate([x, fill], 1)
        fields = {name: grow(name, x) for name, x in fields.items()}
    return Rollout(**fields)


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_padding_with_inactive_slots_changes_nothing(algo):
    cfg = PPOConfig(algo=algo, agent_id=False, num_envs=2, rollout_len=4, minibatches=1, torso="mlp")
    # pursuit has no global state, so MAPPO's critic reads the masked mean of the observations
    small = make_train(cfg, envs_jax.make("pursuit", map_size=20, n_max=2, n_wolves=2))
    big = make_train(cfg, envs_jax.make("pursuit", map_size=20, n_max=3, n_wolves=2))
    params = jax.jit(small.init)(jax.random.key(0)).params
    key = jax.random.key(1)
    loss_small, aux_small = small.loss(params, _batch(small.base, 2, 0, key))
    loss_big, aux_big = big.loss(params, _batch(big.base, 2, 1, key))
    np.testing.assert_allclose(loss_small, loss_big, rtol=1e-5)
    for k in aux_small:
        np.testing.assert_allclose(aux_small[k], aux_big[k], rtol=1e-5, err_msg=k)


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_learns_the_two_step_optimum(algo):
    env = envs_jax.make("two_step")
    tr = make_train(learner_config("two_step", algo), env)
    state, m = jax.jit(tr.train)(jax.random.key(0))
    assert float(tr.greedy_returns(state.params, jax.random.key(5), 32).mean()) == pytest.approx(env.optimal_return)
    assert np.isfinite(np.asarray(m["loss"])).all()


def test_learns_the_goal_optimum():
    env = envs_jax.make("goal", n_agents=1)
    tr = make_train(learner_config("goal", "ippo", {"total_steps": 60_000}), env)
    state, _ = jax.jit(tr.train)(jax.random.key(0))
    key = jax.random.key(5)
    got = tr.greedy_returns(state.params, key, 128)
    start = jax.vmap(env.init_state)(jax.random.split(key, 128))
    best = jax.vmap(env.optimal_returns)(start)[:, 0]
    assert float(got.mean()) == pytest.approx(float(best.mean()), abs=0.02)


def test_bad_configs_are_refused():
    for kw, field in ((dict(algo="nope"), "algo"), (dict(gamma=1.5), "gamma"), (dict(lr=0.0), "lr"),
                      (dict(num_envs=3, rollout_len=3, minibatches=2), "minibatches"), (dict(epochs=0), "epochs")):
        with pytest.raises(ValueError, match=field):
            PPOConfig(**kw)

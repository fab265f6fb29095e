"""COMA: learning on worlds with known optima, the counterfactual baseline, the critic input,
TD(lambda) targets, masks, config validation and determinism.

The two-step run is shared through a module-scoped fixture; everything else is hand-built or tiny.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.core import View
from jaxmarl_lab.learners.coma import COMAConfig, make_train, policy_logp
from jaxmarl_lab.learners.losses import coma_actor_loss, counterfactual_advantage
from jaxmarl_lab.learners.onpolicy import td_lambda_targets
from jaxmarl_lab.sweep import seed_keys

# Learns the two-step game's optimum on every seed tried (126 of 128 seeds with another base seed).
TWO_STEP = dict(num_envs=32, rollout_len=2, total_steps=20_000, gamma=1.0, lr=2e-3, critic_lr=1e-2, optimizer="adam",
                critic_steps=2, target_update=5, ent_coef=0.01, eps_start=0.5, eps_end=0.01, eps_steps=10_000,
                hidden=32, critic_hidden=64)
# Greedy-optimal on the single-agent goal world on 12 of 12 seeds tried.
GOAL = dict(num_envs=16, rollout_len=16, total_steps=80_000, gamma=0.95, lr=1e-3, critic_lr=5e-3, optimizer="adam",
            critic_steps=2, target_update=5, ent_coef=0.01, hidden=64, critic_hidden=64)


@pytest.fixture(scope="module")
def two_step_run():
    """``(trainer, compiled vmapped train, state [2 seeds], metrics, greedy returns [2, 64])``."""
    tr = make_train(COMAConfig(**TWO_STEP), envs_jax.make("two_step"))
    train = jax.jit(jax.vmap(tr.train))
    state, metrics = train(seed_keys(2))
    ret = jax.jit(jax.vmap(lambda p, k: tr.greedy_returns(p, k, 64)))(state.params, seed_keys(2, 100))
    return tr, train, state, jax.device_get(metrics), np.asarray(ret)


# ============================================================================ learning: known optima


def test_two_step_reaches_the_optimum(two_step_run):
    tr, _, state, metrics, ret = two_step_run
    assert float(tr.base.optimal_return(tr.base.init_state(jax.random.key(0)))) == 8.0
    np.testing.assert_array_equal(ret, 8.0)  # both seeds, every greedy episode
    assert {"loss", "return", "actor_loss", "critic_loss", "entropy", "epsilon"} <= set(metrics)
    for k, v in metrics.items():
        assert v.shape == (2, tr.num_updates) and v.dtype == np.float32 and np.isfinite(v).all(), k
    np.testing.assert_array_equal(np.asarray(state.steps), tr.num_updates * tr.steps_per_update)
    np.testing.assert_allclose(metrics["epsilon"][:, 0], 0.5)
    np.testing.assert_allclose(metrics["epsilon"][:, -1], 0.01, rtol=1e-5)
    # the greedy policy: agent 0 goes to 2B, then both play action 1
    obs = jnp.eye(3)[:, None, :].repeat(2, 1)
    logp = jax.vmap(lambda p: tr.policy(p, obs, jnp.ones((3, 2, 2), bool)))(state.params)
    greedy = np.asarray(logp.argmax(-1))
    assert (greedy[:, 0, 0] == 1).all() and (greedy[:, 2] == 1).all()


def test_goal_single_agent_reaches_the_optimal_return():
    env = envs_jax.make("goal", n_agents=1)
    tr = make_train(COMAConfig(**GOAL), env)
    state, metrics = jax.jit(tr.train)(jax.random.key(0))
    key, episodes = jax.random.key(7), 256
    got = np.asarray(jax.jit(lambda p, k: tr.greedy_returns(p, k, episodes))(state.params, key))
    starts = jax.jit(jax.vmap(env.init_state))(jax.random.split(key, episodes))
    best = np.asarray(jax.jit(jax.vmap(env.optimal_return))(starts))  # the per-agent mean (one agent)
    assert best.min() > 0.5 and len(np.unique(best)) > 3  # varied starts, all reachable in time
    assert abs(got.mean() - best.mean()) <= 0.02, (got.mean(), best.mean())
    assert (got <= best + 1e-5).all()
    early = np.asarray(metrics["return"][2:10]).mean()  # training episodes of the first few updates
    assert early < best.mean() - 0.5, early  # the optimum was learned, not there from the start


# ============================================================================ the counterfactual baseline


def test_counterfactual_baseline_and_advantage_on_a_hand_built_critic():
    pi = jnp.asarray([[0.2, 0.5, 0.3], [0.6, 0.4, 0.0]])  # agent 1's third action is illegal
    q = jnp.asarray([[1.0, 4.0, -2.0], [3.0, -1.0, 100.0]])
    action = jnp.asarray([1, 0])
    adv, b = counterfactual_advantage(pi, q, action)
    np.testing.assert_allclose(b, [0.2 + 2.0 - 0.6, 1.8 - 0.4], rtol=1e-6)
    np.testing.assert_allclose(adv, [4.0 - 1.6, 3.0 - 1.4], rtol=1e-6)


def test_actor_gradient_is_minus_advantage_times_score_and_stops_at_the_critic():
    logits = jnp.asarray([[0.3, -0.2, 0.5], [1.0, 0.0, -1.0]])
    mask = jnp.asarray([[True, True, True], [True, True, False]])
    q = jnp.asarray([[1.0, 4.0, -2.0], [3.0, -1.0, 100.0]])
    action, active = jnp.asarray([1, 0]), jnp.asarray([True, True])

    def loss(lg, q):
        return coma_actor_loss(policy_logp(lg, mask), q, action, active, 0.0)[0]

    g_logits, g_q = jax.jit(jax.grad(loss, argnums=(0, 1)))(logits, q)
    pi = np.asarray(jnp.exp(policy_logp(logits, mask)))
    adv = q[np.arange(2), action] - (pi * np.asarray(q)).sum(-1)
    expect = -adv[:, None] * (np.eye(3)[np.asarray(action)] - pi) / 2  # mean over the 2 active slots
    np.testing.assert_allclose(g_logits, expect, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(g_q, 0.0)  # the critic gets no gradient from the actor loss


def test_epsilon_mixed_policy():
    logits, mask = jnp.asarray([2.0, 0.0, 5.0, -1.0]), jnp.asarray([True, True, False, True])
    p = np.exp(policy_logp(logits, mask, 0.3))
    soft = np.exp([2.0, 0.0, -1.0]) / np.exp([2.0, 0.0, -1.0]).sum()
    np.testing.assert_allclose(p[[0, 1, 3]], 0.7 * soft + 0.1, rtol=1e-5)
    assert p[2] == 0.0
    np.testing.assert_allclose(np.exp(policy_logp(logits, mask, 0.0))[[0, 1, 3]], soft, rtol=1e-5)


# ============================================================================ the critic input


def test_critic_input_zeroes_own_and_inactive_action_blocks():
    env = envs_jax.make("goal", n_agents=(1, 3), n_max=3)
    tr = make_train(COMAConfig(hidden=8, critic_hidden=8), env)
    n, a, f, s = 3, env.num_actions, 4, 12
    obs = jnp.arange(n * f, dtype=jnp.float32).reshape(n, f) / 10
    obs = obs.at[2].set(0.0)
    state = jnp.arange(s, dtype=jnp.float32) + 100
    action, active = jnp.asarray([1, 3, 4]), jnp.asarray([True, True, False])
    x = np.asarray(tr.critic_input(obs, state, action, active))
    assert x.shape == (n, s + f + n * a + n) == (n, tr.critic_dim)
    for i in range(n):
        np.testing.assert_array_equal(x[i, :s], state)
        np.testing.assert_allclose(x[i, s: s + f], obs[i])
        np.testing.assert_array_equal(x[i, s + f + n * a:], np.eye(n)[i])
    blocks = x[:, s + f: s + f + n * a].reshape(n, n, a)  # [who sees, whose action, A]
    expect = np.zeros((n, n, a))
    expect[0, 1, 3] = 1.0  # agent 0 sees agent 1's action; agent 2 is inactive
    expect[1, 0, 1] = 1.0  # agent 1 sees agent 0's action
    expect[2, 0, 1] = expect[2, 1, 3] = 1.0  # the (inactive) slot 2 sees both live agents
    np.testing.assert_array_equal(blocks, expect)
    # no global state: the masked mean of the active agents' observations
    x0 = np.asarray(tr.critic_input(obs, None, action, active))
    np.testing.assert_allclose(x0[:, :f], np.broadcast_to(np.asarray(obs[:2]).mean(0), (n, f)), rtol=1e-6)
    # batched inputs give the same rows
    xb = np.asarray(tr.critic_input(obs[None].repeat(2, 0), state[None].repeat(2, 0), action[None].repeat(2, 0),
                                    active[None].repeat(2, 0)))
    np.testing.assert_array_equal(xb[1], x)
    # so Q_i(s, u^{-i}, .) does not depend on agent i's own action, nor on an inactive agent's
    params = jax.jit(tr.critic.init)(jax.random.key(0), jnp.asarray(x))
    qv = jax.jit(lambda u: tr.q_values(params, obs, state, u, active))
    q = qv(action)
    q_own = qv(jnp.asarray([2, 3, 4]))  # agent 0's action changes
    np.testing.assert_array_equal(q[0], q_own[0])
    assert not np.allclose(q[1], q_own[1])  # agent 1 sees it
    q_off = qv(jnp.asarray([1, 3, 0]))  # inactive agent 2's action changes
    np.testing.assert_array_equal(q_off, q)
    # the block-by-block first layer is the critic on the concatenated input
    np.testing.assert_allclose(q, tr.critic.apply(params, tr.critic_input(obs, state, action, active)), rtol=1e-5,
                               atol=1e-6)


# ============================================================================ TD(lambda) targets


def test_td_lambda_targets_by_hand():
    g, lam = 0.9, 0.8
    # column 0: steps 0-1 one episode truncated at step 1, step 2 a one-step episode that terminates,
    # steps 3-4 a new episode that the rollout cuts off; column 1: the agent leaves at step 3.
    reward = jnp.asarray([[1, 1], [2, 1], [3, 1], [4, 1], [5, 1]], jnp.float32)
    nv = jnp.asarray([[10, 5], [20, 5], [30, 5], [40, 5], [50, 5]], jnp.float32)
    terminal = jnp.asarray([[0, 0], [0, 0], [1, 0], [0, 1], [0, 0]], bool)
    cut = jnp.asarray([[0, 0], [1, 0], [1, 0], [0, 1], [0, 0]], bool)
    got = np.asarray(td_lambda_targets(reward, nv, terminal, cut, g, lam))
    c0 = [0.0] * 5
    c0[4] = 5 + g * 50  # the rollout ends: bootstrap from the next value
    c0[3] = 4 + g * ((1 - lam) * 40 + lam * c0[4])
    c0[2] = 3.0  # terminated: no bootstrap
    c0[1] = 2 + g * 20  # truncated: bootstrap from the true last observation's value
    c0[0] = 1 + g * ((1 - lam) * 10 + lam * c0[1])
    c1 = [0.0] * 5
    c1[4] = 1 + g * 5
    c1[3] = 1.0  # the agent left: its own target ends here
    c1[2] = 1 + g * ((1 - lam) * 5 + lam * c1[3])
    c1[1] = 1 + g * ((1 - lam) * 5 + lam * c1[2])
    c1[0] = 1 + g * ((1 - lam) * 5 + lam * c1[1])
    np.testing.assert_allclose(got, np.stack([c0, c1], 1), rtol=1e-6)
    np.testing.assert_allclose(c0[:2], [17.2, 20.0], rtol=1e-6)  # the numbers written out once
    # lambda = 0 is the one-step target
    one = np.asarray(td_lambda_targets(reward, nv, terminal, cut, g, 0.0))
    np.testing.assert_allclose(one, reward + g * nv * (1 - terminal), rtol=1e-6)


def test_critic_targets_bootstrap_truncations_from_the_final_view_but_not_terminations():
    tr = make_train(COMAConfig(hidden=8, critic_hidden=8, td_lambda=0.5), envs_jax.make("two_step"))
    eye = jnp.eye(3)
    # env 0: step 0 in state 1, step 1 truncated in 2B; env 1: step 0 terminates, step 1 ends the rollout
    obs = jnp.stack([jnp.stack([eye[0], eye[0]]), jnp.stack([eye[2], eye[0]])])[:, :, None].repeat(2, 2)  # [T, E, n, 3]
    fin_obs = jnp.stack([jnp.stack([eye[2], eye[1]]), jnp.stack([eye[1], eye[2]])])[:, :, None].repeat(2, 2)
    ones = jnp.ones((2, 2, 2), bool)
    final = View(obs=fin_obs, active=ones, action_mask=jnp.ones((2, 2, 2, 2), bool), state=fin_obs[:, :, 0])
    traj = dict(obs=obs, state=obs[:, :, 0], action=jnp.asarray([[[1, 0], [0, 1]], [[1, 1], [0, 0]]]), active=ones,
                final=final, final_action=jnp.asarray([[[0, 1], [1, 1]], [[1, 0], [1, 1]]]),
                reward=jnp.asarray([[[0.0] * 2, [3.0] * 2], [[8.0] * 2, [0.0] * 2]]),
                terminated=jnp.asarray([[False, True], [False, False]]),
                done=jnp.asarray([[False, True], [True, False]]))
    # an agent that leaves (active now, inactive in the final view) gets no bootstrap either
    left = traj | {"final": final.replace(active=ones.at[1, 1, 0].set(False))}
    g, lam = 0.9, 0.5

    @jax.jit
    def compute(key):
        k_a, k_c = jax.random.split(key)
        params = {"actor": tr.actor.init(k_a, obs[0, 0]),
                  "critic": tr.critic.init(k_c, jnp.zeros((2, tr.critic_dim)))}
        target = jax.tree.map(lambda x: x + 0.3, params["critic"])  # non-trivial target values
        q = tr.q_values(target, obs, traj["state"], traj["action"], ones)
        q_taken = jnp.take_along_axis(q, traj["action"][..., None], -1)[..., 0]
        q_fin = tr.q_values(target, fin_obs, final.state, traj["final_action"], ones)
        v_fin = (jnp.exp(tr.policy(params, fin_obs, final.action_mask)) * q_fin).sum(-1)
        return tr.targets(params, target, traj, g), tr.targets(params, target, left, g), q_taken, v_fin

    y, y2, q_taken, v_fin = (np.asarray(x) for x in compute(jax.random.key(1)))
    assert np.abs(v_fin).min() > 1e-3 and not np.allclose(v_fin[1, 0], q_taken[1, 0])
    np.testing.assert_allclose(y[1, 0], 8.0 + g * v_fin[1, 0], rtol=1e-5)  # truncated: the final view's value
    np.testing.assert_allclose(y[0, 0], 0.0 + g * ((1 - lam) * q_taken[1, 0] + lam * y[1, 0]), rtol=1e-5)
    np.testing.assert_allclose(y[0, 1], 3.0, rtol=1e-6)  # terminated: no bootstrap
    np.testing.assert_allclose(y[1, 1], 0.0 + g * v_fin[1, 1], rtol=1e-5)  # the rollout ends: bootstrap
    assert y2[1, 1, 0] == 0.0 and y[1, 1, 0] != 0.0  # the leaver's target is its reward (0)
    np.testing.assert_allclose(y2[0], y[0], rtol=1e-6)


# ============================================================================ masks


def test_padding_with_inactive_slots_leaves_the_actor_loss_unchanged():
    rng = np.random.default_rng(3)
    b, n, pad, a = 6, 3, 2, 4
    logits = jnp.asarray(rng.normal(size=(b, n, a)), jnp.float32)
    mask = rng.random((b, n, a)) < 0.7
    mask[..., 0] = True
    action = np.asarray([[rng.choice(np.flatnonzero(m)) for m in row] for row in mask], np.int32)
    mask, action = jnp.asarray(mask), jnp.asarray(action)
    q = jnp.asarray(rng.normal(size=(b, n, a)) * 3, jnp.float32)
    active = jnp.asarray(rng.random((b, n)) < 0.6).at[:, 0].set(True)
    junk = [jnp.asarray(rng.normal(size=(b, pad, a)) * 50, jnp.float32), jnp.ones((b, pad, a), bool),
            jnp.asarray(rng.normal(size=(b, pad, a)) * 99, jnp.float32), jnp.full((b, pad), 2, jnp.int32)]

    @jax.jit
    def loss(lg, m, qq, u, act):
        return coma_actor_loss(policy_logp(lg, m, 0.1), qq, u, act, 0.05)

    base, aux = loss(logits, mask, q, action, active)
    cat = [jnp.concatenate([x, j], 1) for x, j in zip((logits, mask, q, action), junk, strict=True)]
    padded, aux_p = loss(*cat, jnp.concatenate([active, jnp.zeros((b, pad), bool)], 1))
    np.testing.assert_allclose(padded, base, rtol=1e-6)
    for name in aux:
        np.testing.assert_allclose(aux_p[name], aux[name], rtol=1e-6)
    # inactive real slots do not count either: scrambling them changes nothing ...
    off = ~active[..., None]
    scrambled = loss(jnp.where(off, 77.0, logits), mask, jnp.where(off, -55.0, q), action, active)[0]
    np.testing.assert_allclose(scrambled, base, rtol=1e-6)
    # ... and the test would notice a leak: the same junk slots marked active change the loss
    leaky = loss(*cat, jnp.concatenate([active, jnp.ones((b, pad), bool)], 1))[0]
    assert abs(float(leaky) - float(base)) > 1e-3


# ============================================================================ config and determinism


@pytest.mark.parametrize("field, value", [
    ("algo", "ppo"), ("num_envs", 0), ("rollout_len", -1), ("total_steps", 1.5), ("critic_steps", 0),
    ("target_update", 0), ("eps_steps", 0), ("hidden", 0), ("critic_hidden", True), ("gamma", 1.1),
    ("td_lambda", -0.1), ("reward_alpha", 2.0), ("eps_start", 1.5), ("eps_end", -0.01), ("lr", 0.0),
    ("critic_lr", -1e-3), ("max_grad_norm", 0.0), ("ent_coef", -0.1), ("optimizer", "sgd"), ("torso", "rnn"),
])
def test_bad_config_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        COMAConfig(**{field: value})


def test_config_round_trips_through_to_dict():
    cfg = COMAConfig(**TWO_STEP)
    assert COMAConfig(**cfg.to_dict()) == cfg
    d = COMAConfig().to_dict()
    assert (d["lr"], d["max_grad_norm"], d["gamma"], d["td_lambda"], d["optimizer"]) == (5e-4, 10.0, 0.99, 0.8,
                                                                                          "rmsprop")


def test_same_seed_same_metrics(two_step_run):
    tr, train, state, metrics, _ = two_step_run
    state2, metrics2 = train(seed_keys(2))
    for k in metrics:
        np.testing.assert_array_equal(np.asarray(metrics2[k]), metrics[k], err_msg=k)
    for x, y in zip(jax.tree.leaves(state2.params), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # a different seed gives a different run
    _, other = train(seed_keys(2, 50))
    assert not np.array_equal(np.asarray(other["critic_loss"]), metrics["critic_loss"])

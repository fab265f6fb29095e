"""Reach rules as hand-built scenarios: movement, clipping, stop, reward, truncation, inactive slots, the optimum.

The contract test (``test_contract.py``) checks the world, in both its mixed and its
``continuous_only`` form, against the environment protocol.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.core import Box, Discrete
from envs_jax.reach import ReachState


def state(pos, target, t=0, n_max=3):
    """A hand-built state: agents in the first ``len(pos)`` slots."""
    p = np.zeros((n_max, 2), np.float32)
    g = np.zeros((n_max, 2), np.float32)
    p[: len(pos)], g[: len(target)] = pos, target
    return ReachState(pos=jnp.asarray(p), target=jnp.asarray(g), active=jnp.arange(n_max) < len(pos),
                      t=jnp.asarray(t, jnp.int32))


def mixed(move, stop=None, n_max=3):
    m = np.zeros((n_max, 2), np.float32)
    m[: len(move)] = move
    s = np.zeros(n_max, np.int32)
    if stop is not None:
        s[: len(stop)] = stop
    return {"move": jnp.asarray(m), "stop": jnp.asarray(s)}


def greedy(env, st):
    """The optimal policy: every coordinate at full speed toward the target, never stopping."""
    move = jnp.clip((st.target - st.pos) / env.cfg.speed, -1.0, 1.0)
    return move if env.cfg.continuous_only else {"move": move, "stop": jnp.zeros(env.n_max, jnp.int32)}


@pytest.fixture(scope="module")
def env():
    return envs_jax.make("reach")


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


def test_registered_with_its_spaces(env):
    assert "reach" in envs_jax.list_envs()
    assert env.action_spec == {"move": Box((2,), -1.0, 1.0), "stop": Discrete(2)}
    assert (env.n_max, env.num_actions, env.obs_shape, env.state_shape) == (3, 2, (4,), (12,))
    flat = envs_jax.make("reach", continuous_only=True)
    assert flat.action_spec == Box((2,), -1.0, 1.0) and flat.num_actions == 1
    assert envs_jax.AutoReset(flat).action_spec == flat.action_spec


def test_moves_by_speed_times_the_clipped_action(env, step):
    st = state([(0.5, 0.5), (0.5, 0.5)], [(0.9, 0.9), (0.9, 0.9)])
    _, ts = step(jax.random.key(0), st, mixed([(1.0, -0.5), (3.0, -7.0)]))
    np.testing.assert_allclose(ts.obs[0, :2], [0.6, 0.45], atol=1e-6)
    np.testing.assert_allclose(ts.obs[1, :2], [0.6, 0.4], atol=1e-6)  # each coordinate clipped to [-1, 1]
    np.testing.assert_allclose(ts.obs[:2, 2:], [(0.9, 0.9)] * 2)  # targets stay put


def test_positions_stay_in_the_unit_square(env, step):
    st = state([(0.95, 0.02)], [(0.5, 0.5)])
    _, ts = step(jax.random.key(0), st, mixed([(1.0, -1.0)]))
    np.testing.assert_allclose(ts.obs[0, :2], [1.0, 0.0])


def test_stop_keeps_the_agent_in_place(env, step):
    st = state([(0.2, 0.3), (0.2, 0.3)], [(0.8, 0.8), (0.8, 0.8)])
    nxt, ts = step(jax.random.key(0), st, mixed([(1.0, 1.0), (1.0, 1.0)], stop=[1, 0]))
    np.testing.assert_allclose(nxt.pos[:2], [(0.2, 0.3), (0.3, 0.4)], atol=1e-6)
    np.testing.assert_allclose(ts.reward[:2], -np.linalg.norm([(0.6, 0.5), (0.5, 0.4)], axis=1), atol=1e-6)


def test_reward_is_minus_the_distance_after_the_move(env, step):
    st = state([(0.1, 0.1), (0.5, 0.5)], [(0.4, 0.5), (0.55, 0.5)])
    _, ts = step(jax.random.key(0), st, mixed([(1.0, 1.0), (0.5, 0.0)]))
    np.testing.assert_allclose(ts.reward, [-np.hypot(0.2, 0.3), 0.0, 0.0], atol=1e-6)  # arrived: 0; slot 2: inactive
    assert ts.reward.dtype == jnp.float32


def test_continuous_only_takes_a_plain_array():
    flat = envs_jax.make("reach", continuous_only=True)
    _, ts = jax.jit(flat.step)(jax.random.key(0), state([(0.5, 0.5)], [(0.5, 0.9)]),
                               jnp.asarray([(0.0, 2.0), (1.0, 1.0), (1.0, 1.0)]))
    np.testing.assert_allclose(ts.obs[0, :2], [0.5, 0.6], atol=1e-6)
    np.testing.assert_allclose(ts.reward, [-0.3, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(ts.action_mask, np.ones((3, 1), bool))


def test_truncated_after_max_steps_never_terminated(env, step):
    st, ts = env.reset(jax.random.key(1))
    for t in range(1, 21):
        st, ts = step(jax.random.key(t), st, mixed([(0.3, -0.2)] * 3))
        assert not bool(ts.terminated)
        assert bool(ts.truncated) == (t == 20), t


def test_inactive_slots_are_blank_and_ignore_actions(env, step):
    st = state([(0.2, 0.3)], [(0.7, 0.1)])
    view = env.observe(st)
    np.testing.assert_array_equal(view.obs[1:], 0.0)
    np.testing.assert_array_equal(view.action_mask, [[True, True], [False, True], [False, True]])  # stop: the no-op
    a = step(jax.random.key(0), st, mixed([(1.0, 0.0), (1.0, 1.0), (-1.0, 0.5)]))
    b = step(jax.random.key(0), st, mixed([(1.0, 0.0)], stop=[0, 1, 1]))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    nxt, ts = a
    np.testing.assert_array_equal(nxt.pos[1:], 0.0)
    np.testing.assert_array_equal(ts.reward[1:], 0.0)


def test_reset_draws_starts_and_targets_in_the_square(env):
    st, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(2), 256))
    act = np.asarray(st.active)
    counts = act.sum(1)
    assert set(counts.tolist()) == {1, 2, 3}
    for x in (st.pos, st.target):
        x = np.asarray(x)
        assert (x[act] >= 0).all() and (x[act] <= 1).all() and (x[~act] == 0).all()
        assert x[act].std() > 0.2  # spread over the square
    np.testing.assert_array_equal(np.asarray(ts.obs), np.concatenate([st.pos, st.target], -1))


@pytest.mark.parametrize("pos, target, t, expect", [
    ((0.5, 0.5), (0.5, 0.8), 0, -(0.2 + 0.1)),  # straight: 0.2, 0.1, then on the target
    ((0.1, 0.1), (0.4, 0.2), 0, -(0.2 + 0.1)),  # diagonal first: (0.2, 0), (0.1, 0), (0, 0)
    ((0.0, 0.0), (0.3, 0.3), 0, -np.hypot(0.2, 0.2) - np.hypot(0.1, 0.1)),
    ((0.0, 0.0), (1.0, 0.0), 17, -(0.9 + 0.8 + 0.7)),  # only 3 steps left
    ((0.3, 0.3), (0.3, 0.3), 0, 0.0),
])
def test_optimal_return_by_hand(env, pos, target, t, expect):
    got = env.optimal_return(state([pos], [target], t=t))
    assert got.shape == () and got.dtype == jnp.float32
    np.testing.assert_allclose(got, expect, atol=1e-5)


def test_optimal_return_is_the_mean_over_active_agents(env):
    two = state([(0.5, 0.5), (0.3, 0.3)], [(0.5, 0.8), (0.3, 0.3)])  # -0.3 and 0: inactive slot 2 not counted
    np.testing.assert_allclose(env.optimal_return(two), -0.15, atol=1e-5)


def test_metadata(env):
    assert env.max_steps == 20 and env.agent_range == (1, 3) and env.pos_extent == 1.0
    assert env.obs_channels == ("x", "y", "target_x", "target_y") and env.channel("target_y") == 3


def test_greedy_policy_earns_the_optimal_return_and_nothing_beats_it(env):
    """From 64 random starts: the straight-to-target policy earns optimal_return; noisy ones earn less."""
    starts, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), 64))
    best = np.asarray(jax.jit(jax.vmap(env.optimal_return))(starts))  # [64], the mean over each episode's agents

    def episode(st, key, noise):
        def body(carry, k):
            st, total = carry
            a = greedy(env, st)
            a = {**a, "move": a["move"] + noise * jax.random.normal(k, a["move"].shape)}
            st, ts = env.step(k, st, a)
            return (st, total + ts.reward), None

        return jax.lax.scan(body, (st, jnp.zeros(env.n_max)), jax.random.split(key, env.cfg.max_steps))[0][1]

    keys = jax.random.split(jax.random.key(4), 64)
    exact = np.asarray(jax.jit(jax.vmap(lambda s, k: episode(s, k, 0.0)))(starts, keys))
    noisy = np.asarray(jax.jit(jax.vmap(lambda s, k: episode(s, k, 0.5)))(starts, keys))
    act = np.asarray(starts.active)
    exact, noisy = ((x * act).sum(1) / act.sum(1) for x in (exact, noisy))
    np.testing.assert_allclose(exact, best, atol=1e-4)
    assert (noisy < best - 1e-4).mean() > 0.9 and (noisy <= best + 1e-4).all()
    assert best.min() < -1.0 and best.max() > -0.5  # varied starts


@pytest.mark.parametrize("bad, field", [
    (dict(speed=0.0), "speed"), (dict(speed=True), "speed"), (dict(continuous_only=1), "continuous_only"),
    (dict(n_agents=4), "n_agents"), (dict(max_steps=0), "max_steps"), (dict(walls=1), "unknown"),
])
def test_config_errors(bad, field):
    with pytest.raises(ValueError, match=field):
        envs_jax.make("reach", **bad)

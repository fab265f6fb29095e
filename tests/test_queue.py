"""Cooperative Queue (``envs_jax.queue``) on hand-built scenarios with known answers."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.queue import Queue, QueueState

UP, LEFT, STAY, RIGHT, DOWN = 0, 1, 2, 3, 4
IN_LINE, OUT = 1.0 - 0.2, -0.2

ENV = Queue(**Queue.small)  # map 12, 2-3 agents in 4 slots


@functools.cache
def jitted(env):
    return jax.jit(env.step), jax.jit(env.observe)


def state_of(make_bodies, pos, env=ENV, t=0):
    bodies = make_bodies(env.grid, pos)
    return QueueState(bodies=bodies, n_agents=jnp.asarray(len(pos), jnp.int32), t=jnp.asarray(t, jnp.int32))


def step(state, chosen=None, env=ENV):
    acts = np.full(env.n_max, STAY, np.int32)
    for s, a in (chosen or {}).items():
        acts[s] = a
    new, ts = jitted(env)[0](jax.random.PRNGKey(0), state, jnp.asarray(acts))
    return new, jax.tree.map(np.asarray, ts)


def test_metadata():
    env = envs_jax.make("queue")
    assert (env.cfg.map_size, env.max_steps, env.agent_range, env.n_max) == (30, 300, (3, 5), 5)
    assert env.num_actions == 5 and env.noop == STAY  # speed 1 and no attack: the 5 moves only
    assert env.obs_shape == (11, 11, 3) and env.obs_channels == ("wall", "own_presence", "own_hp")
    assert env.state_shape == (15,) and env.pos_extent == 29.0 and not env.ends_early


def test_row_earns_the_line_reward(make_bodies):
    _, ts = step(state_of(make_bodies, {0: (3, 5), 1: (4, 5), 2: (5, 5)}))
    np.testing.assert_allclose(ts.reward, [IN_LINE, IN_LINE, IN_LINE, 0.0], rtol=1e-6)
    assert ts.info["in_line"] == 1 and not ts.terminated and not ts.truncated


def test_stepping_out_breaks_the_line(make_bodies):
    state = state_of(make_bodies, {0: (3, 5), 1: (4, 5), 2: (5, 5)})
    _, ts = step(state, {2: DOWN})
    np.testing.assert_allclose(ts.reward, [OUT, OUT, OUT, 0.0], rtol=1e-6)
    assert ts.info["in_line"] == 0


def test_the_line_is_checked_after_the_moves(make_bodies):
    new, ts = step(state_of(make_bodies, {0: (3, 5), 1: (4, 5), 2: (5, 6)}), {2: UP})
    assert np.asarray(new.bodies.pos)[2].tolist() == [5, 5]
    np.testing.assert_allclose(ts.reward[:3], IN_LINE, rtol=1e-6)


def test_a_column_counts_and_a_gap_does_not(make_bodies):
    _, ts = step(state_of(make_bodies, {0: (7, 4), 1: (7, 2), 2: (7, 3)}))
    np.testing.assert_allclose(ts.reward[:3], IN_LINE, rtol=1e-6)
    for pos in ({0: (3, 5), 1: (4, 5), 2: (6, 5)}, {0: (7, 2), 1: (7, 3), 2: (7, 5)}, {0: (3, 5), 1: (4, 6)}):
        _, ts = step(state_of(make_bodies, pos))
        np.testing.assert_allclose(ts.reward[: len(pos)], OUT, rtol=1e-6)
        assert (ts.reward[len(pos):] == 0).all()


def test_inactive_slots_do_not_count(make_bodies, tree_equal):
    state = state_of(make_bodies, {0: (3, 5), 2: (4, 5)})  # slots 1 and 3 inactive
    state = state.replace(bodies=state.bodies.replace(pos=state.bodies.pos.at[1].set(jnp.array([9, 9]))))
    new1, ts1 = step(state)
    np.testing.assert_allclose(ts1.reward, [IN_LINE, 0.0, IN_LINE, 0.0], rtol=1e-6)
    new2, ts2 = step(state, {1: UP, 3: RIGHT})  # their actions are ignored
    assert tree_equal((new1, ts1), (new2, ts2))
    assert (ts1.obs[[1, 3]] == 0).all() and (ts1.state.reshape(4, 3)[[1, 3]] == 0).all()
    assert ts1.action_mask[[1, 3]].tolist() == [[False, False, True, False, False]] * 2
    assert ts1.action_mask[[0, 2]].all()


def test_a_lone_agent_is_always_in_line(make_bodies):
    env = Queue(map_size=8, n_agents=1, n_max=2)
    _, ts = step(state_of(make_bodies, {0: (3, 3)}, env), {0: RIGHT}, env)
    np.testing.assert_allclose(ts.reward, [IN_LINE, 0.0], rtol=1e-6)


def test_global_state_and_views(make_bodies):
    state = state_of(make_bodies, {0: (1, 1), 1: (2, 1), 2: (10, 10)})
    view = jax.tree.map(np.asarray, jitted(ENV)[1](state))
    assert view.state.shape == ENV.state_shape and view.state.dtype == np.float32
    np.testing.assert_allclose(view.state.reshape(4, 3), [[1 / 11, 1 / 11, 1], [2 / 11, 1 / 11, 1],
                                                          [10 / 11, 10 / 11, 1], [0, 0, 0]], rtol=1e-6)
    np.testing.assert_allclose(view.pos, view.state.reshape(4, 3)[:, :2])
    c = ENV.obs_shape[0] // 2
    own = view.obs[..., ENV.channel("own_presence")]
    assert own[0, c, c] == 255 and own[0, c, c + 1] == 255 and own[1, c, c - 1] == 255  # each other, side by side
    assert view.obs[0, c - 1, c, ENV.channel("wall")] == 255  # the border wall above
    assert own[2].sum() == 255  # alone in its view


def test_count_is_drawn_per_episode():
    env = envs_jax.make("queue")
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    states, ts = jax.jit(jax.vmap(env.reset))(keys)
    active = np.asarray(ts.active)
    counts = active.sum(1)
    assert set(counts.tolist()) == {3, 4, 5}
    assert (counts == np.asarray(states.n_agents)).all()
    assert (active == (np.arange(5) < counts[:, None])).all()  # active = the first n slots, all placed
    assert ts.state.shape == (64, *env.state_shape)
    pos = np.asarray(states.bodies.pos)
    for p, n in zip(pos, counts, strict=True):  # distinct interior cells
        assert len({tuple(c) for c in p[:n]}) == n and ((p[:n] >= 1) & (p[:n] <= 28)).all()


def test_episodes_end_only_by_truncation(make_bodies):
    env = Queue(**{**Queue.small, "max_steps": 3})
    state = state_of(make_bodies, {0: (3, 5), 1: (4, 5)}, env)
    ends = []
    for _ in range(3):
        state, ts = step(state, env=env)
        ends.append((bool(ts.terminated), bool(ts.truncated)))
    assert ends == [(False, False), (False, False), (False, True)]


@pytest.mark.parametrize("overrides, match", [
    (dict(map_size=6), "too small: a line of 5 agents"),
    (dict(map_size=8, n_agents=(2, 3), n_max=20), "too small: agents and walls need"),
    (dict(walls=0.6), "too small"),
    (dict(walls=1.0), "walls"),
    (dict(n_agents=(4, 3)), "n_agents"),
    (dict(n_agents=(0, 3)), "n_agents"),
    (dict(n_agents=(3, 6)), "exceeds n_max"),
    (dict(map_size=2), "map_size"),
    (dict(max_steps=0), "max_steps"),
    (dict(speed=2.0, colour=1), "unknown option"),
])
def test_bad_configs_raise(overrides, match):
    with pytest.raises(ValueError, match=match):
        Queue(**overrides)

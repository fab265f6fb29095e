"""The goal world's rules on hand-built starts (default 7 x 7 map, interior cells 1..5).

A state comes from :func:`craft` (agents and goals at given cells, the other slots
inactive); actions are the engine's speed-1 moves: up, left, stay, right, down.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make
from envs_jax.goal import GoalState
from envs_jax.grid import Bodies

UP, LEFT, STAY, RIGHT, DOWN = range(5)
N = 3  # n_max
KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def env():
    return make("goal")


@functools.cache
def jitted(env):
    return jax.jit(env.step)


def craft(env, agents: list, goals: list, t: int = 0) -> GoalState:
    """Agents in slots ``0..k-1`` at the cells ``agents`` with goals ``goals``; other slots inactive."""
    g = env.grid
    pos, goal = np.zeros((g.n, 2), np.int32), np.zeros((g.n, 2), np.int32)
    alive = np.arange(g.n) < len(agents)
    pos[: len(agents)], goal[: len(goals)] = agents, goals
    m = g.paint(jnp.asarray(g.base_map()), jnp.asarray(pos), jnp.asarray(alive))
    bodies = Bodies(map=m, pos=jnp.asarray(pos), hp=jnp.ones(g.n, jnp.float32), alive=jnp.asarray(alive))
    return GoalState(bodies=bodies, goal=jnp.asarray(goal), n_agents=jnp.asarray(len(agents), jnp.int32),
                     t=jnp.asarray(t, jnp.int32))


def run(env, state, *joint):
    """Step with each joint action (dict slot -> action; others stay); the list of time steps."""
    out = []
    for chosen in joint:
        a = np.full(env.n_max, STAY, np.int32)
        for s, v in chosen.items():
            a[s] = v
        state, ts = jitted(env)(KEY, state, jnp.asarray(a))
        out.append((state, ts))
    return out


def test_spaces_and_moves(env):
    assert (env.n_max, env.num_actions, env.obs_shape, env.state_shape) == (3, 5, (4,), (12,))
    assert env.obs_dtype == jnp.float32 and env.obs_scale == 1.0
    moves = env.grid.groups[0].body.moves.tolist()
    assert moves == [[0, -1], [-1, 0], [0, 0], [1, 0], [0, 1]]  # up, left, stay, right, down


def test_observation_is_scaled_coordinates(env):
    ts = env.observe(craft(env, [(1, 2)], [(5, 5)]))
    np.testing.assert_allclose(ts.obs, [[1 / 6, 2 / 6, 5 / 6, 5 / 6], [0] * 4, [0] * 4], rtol=1e-6)
    np.testing.assert_allclose(ts.state, np.asarray(ts.obs).reshape(-1))
    assert ts.active.tolist() == [True, False, False]
    assert ts.action_mask[0].all() and ts.action_mask[1:].sum(1).tolist() == [1, 1]  # inactive: "stay" only
    assert ts.action_mask[1:, STAY].all()


def test_walk_to_the_goal_and_leave(env):
    start = craft(env, [(1, 1)], [(3, 1)])
    (s1, t1), (s2, t2), (s3, t3) = run(env, start, {0: RIGHT}, {0: RIGHT}, {0: LEFT})
    assert t1.reward.tolist() == pytest.approx([-0.05, 0, 0]) and not t1.terminated and t1.active[0]
    assert t2.reward.tolist() == pytest.approx([1.0, 0, 0])  # arrival pays +1, no step penalty
    assert t2.terminated and not t2.truncated and not t2.active.any()
    assert (np.asarray(t2.obs) == 0).all() and (np.asarray(t2.state) == 0).all()
    assert int(t2.info["arrived"]) == 1
    assert int(env.grid.unpad(s2.bodies.map)[1, 3]) == env.grid.empty  # removed from the map
    # stepping on after the end: nothing moves, nothing is paid
    assert (np.asarray(t3.reward) == 0).all() and t3.terminated and not t3.active.any()
    total = float(t1.reward[0] + t2.reward[0])
    assert total == pytest.approx(float(env.optimal_return(start))) == pytest.approx(0.95)


def test_walls_block_and_cost_the_step_penalty(env):
    (s, ts), = run(env, craft(env, [(1, 1)], [(5, 5)]), {0: UP})
    assert s.bodies.pos[0].tolist() == [1, 1] and float(ts.reward[0]) == pytest.approx(-0.05)


def test_arrived_agent_leaves_so_others_pass(env):
    # agent 0 steps right onto its goal (2, 1) while agent 1 contests that cell on its way to (1, 1)
    start = craft(env, [(1, 1), (3, 1)], [(2, 1), (1, 1)])
    (s1, t1), (s2, t2), (s3, t3) = run(env, start, {0: RIGHT, 1: LEFT}, {1: LEFT}, {1: LEFT})
    assert t1.reward.tolist() == pytest.approx([1.0, -0.05, 0])  # slot 0 wins the contested cell
    assert s1.bodies.pos[1].tolist() == [3, 1] and t1.active.tolist() == [False, True, False]
    assert not t1.terminated  # one agent is still out
    assert s2.bodies.pos[1].tolist() == [2, 1]  # through the cell where agent 0 arrived
    assert t2.reward.tolist() == pytest.approx([0, -0.05, 0])
    assert t3.reward.tolist() == pytest.approx([0, 1.0, 0]) and t3.terminated and int(t3.info["arrived"]) == 1


def test_agents_block_each_other(env):
    start = craft(env, [(1, 1), (2, 1)], [(5, 5), (5, 4)])
    (s, ts), = run(env, start, {0: RIGHT})  # into a cell that agent 1 keeps
    assert s.bodies.pos[:2].tolist() == [[1, 1], [2, 1]] and ts.reward.tolist() == pytest.approx([-0.05, -0.05, 0])


def test_truncated_at_max_steps():
    env = make("goal", max_steps=20)
    steps = run(env, craft(env, [(1, 1)], [(5, 5)]), *[{}] * 20)
    ts = [t for _, t in steps]
    assert [bool(t.truncated) for t in ts] == [False] * 19 + [True]
    assert not any(bool(t.terminated) for t in ts)
    assert sum(float(t.reward[0]) for t in ts) == pytest.approx(-1.0)
    assert all((np.asarray(t.reward)[1:] == 0).all() for t in ts)  # inactive slots get nothing


def test_local_view():
    env = make("goal", local_view=True)
    assert env.obs_shape == (13,)
    obs = np.asarray(env.observe(craft(env, [(1, 1), (2, 1)], [(5, 5), (5, 4)])).obs)
    # 3 x 3 around (1, 1), row-major: walls above and left, agent 1 on the right, itself not counted
    assert obs[0, 4:].tolist() == [1, 1, 1, 1, 0, 1, 1, 0, 0]
    assert obs[1, 4:].tolist() == [1, 1, 1, 1, 0, 0, 0, 0, 0]
    assert (obs[2] == 0).all()
    assert len(env.obs_channels) == 13 and obs[0, env.channel("blocked_e")] == 1 == obs[0, env.channel("blocked_n")]
    assert obs[0, env.channel("blocked_s")] == 0 and obs[0, env.channel("goal_x")] == pytest.approx(5 / 6)


def test_metadata(env):
    assert env.max_steps == 20 and env.agent_range == (1, 3) and env.pos_extent == 6.0
    assert env.obs_channels == ("x", "y", "goal_x", "goal_y")
    ts = env.observe(craft(env, [(1, 2), (4, 5)], [(5, 5), (1, 1)]))
    np.testing.assert_allclose(np.asarray(ts.pos)[:2] * env.pos_extent, [(1, 2), (4, 5)], atol=1e-5)  # cells


def test_optimal_return(env):
    state = craft(env, [(1, 1), (3, 3)], [(5, 5), (3, 4)])
    assert float(env.optimal_return(state)) == pytest.approx((1 - 0.05 * 7 + 1.0) / 2)  # d = 8, 1: the mean
    late = craft(env, [(1, 1)], [(5, 5)], t=15)  # 5 steps left: the goal is out of reach
    assert float(env.optimal_return(late)) == pytest.approx(-0.05 * 5)
    short = make("goal", step_penalty=-0.1, goal_reward=2.0)
    assert float(short.optimal_return(craft(short, [(1, 1)], [(1, 4)]))) == pytest.approx(2 - 0.1 * 2)
    assert env.optimal_return(state).shape == () and env.optimal_return(state).dtype == jnp.float32


def test_walking_straight_earns_the_optimum():
    """A lone agent that walks straight to its goal earns ``optimal_return`` of its start."""
    env = make("goal", n_agents=1)

    def episode(key):
        state, ts = env.reset(key)

        def step(carry, k):
            state, ts = carry
            d = state.goal[0] - state.bodies.pos[0]
            a = jnp.select([d[0] > 0, d[0] < 0, d[1] > 0, d[1] < 0], [RIGHT, LEFT, DOWN, UP], STAY)
            state, ts = env.step(k, state, jnp.full(env.n_max, STAY).at[0].set(a))
            return (state, ts), ts.reward

        _, rewards = jax.lax.scan(step, (state, ts), jax.random.split(key, env.cfg.max_steps))
        return rewards.sum(0)[0], env.optimal_return(state)

    got, best = jax.jit(jax.vmap(episode))(jax.random.split(KEY, 64))
    np.testing.assert_allclose(got, best, atol=1e-5)
    assert (np.asarray(best) > 0.6).all()


def test_reset_draws_distinct_interior_cells(env):
    states, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(KEY, 256))
    n = np.asarray(states.n_agents)
    assert set(n.tolist()) == {1, 2, 3} and (np.asarray(ts.active).sum(1) == n).all()
    pos, goal = np.asarray(states.bodies.pos), np.asarray(states.goal)
    for i in range(256):
        cells = np.concatenate([pos[i, : n[i]], goal[i, : n[i]]])
        assert ((cells >= 1) & (cells <= 5)).all()
        assert len({tuple(c) for c in cells}) == 2 * n[i]  # starts and goals all distinct
        assert (pos[i, n[i]:] == 0).all() and (goal[i, n[i]:] == 0).all()


BAD = [
    (dict(n_agents=(1, 4)), "n_agents"),
    (dict(n_agents=0), "n_agents"),
    (dict(n_max=0), "n_max"),
    (dict(map_size=4), "map_size"),  # 6 cells for 3 agents and goals, only 4 inside
    (dict(map_size=2), "map_size"),
    (dict(max_steps=0), "max_steps"),
    (dict(local_view=1), "local_view"),
    (dict(goals=3), "goals"),
]


@pytest.mark.parametrize("overrides,word", BAD, ids=[f"{next(iter(o))}-{i}" for i, (o, _) in enumerate(BAD)])
def test_bad_config_raises(overrides, word):
    with pytest.raises(ValueError, match=word):
        make("goal", **overrides)

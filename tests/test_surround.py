"""Surrounded's rules on hand-built layouts (the default 11 x 11 map, a 9 x 9 interior, no random obstacles).

A state comes from ``env.reset`` with ``state.world.bodies`` replaced by hand-painted bodies;
both teams are driven by fixed actions through ``env.transition_teams`` (whose ``rewards``
are the agents', then the target's). Agents and the target are 1x1 with 5 moves (0 up,
1 left, 2 stay, 3 right, 4 down). Slots: agents 0-3, the target 4.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make
from envs_jax.surround import Surround

WORLD = "surround"  # conftest's env, teams and base fixtures build it with SMALL
SMALL = dict(n_agents=2, n_max=4, n_obstacles=0)
UP, LEFT, STAY, RIGHT, DOWN = 0, 1, 2, 3, 4
T = 4  # the target's slot
AROUND = {0: (4, 5), 1: (6, 5), 2: (5, 4), 3: (5, 6)}  # the four sides of (5, 5)


def craft(env, base, make_bodies, pos, walls=(), t=0):
    """``base`` (a Match) with bodies at ``pos`` ``{slot: (x, y)}`` and obstacle cells ``walls`` at step ``t``."""
    bodies = make_bodies(env.grid, pos, None, walls)
    n_a = sum(s < T for s in pos)
    world = base.world.replace(bodies=bodies, n_agents=jnp.asarray(n_a, jnp.int32),
                               n_target=jnp.asarray(len(pos) - n_a, jnp.int32),
                               n_obstacles=jnp.asarray(len(walls), jnp.int32), t=jnp.asarray(t, jnp.int32))
    return base.replace(world=world)


def step(teams, world, agent_moves=None, target_move=STAY, key=1):
    a = np.full(4, STAY, np.int32)
    for s, v in (agent_moves or {}).items():
        a[s] = v
    world, out = teams(jax.random.PRNGKey(key), world, jnp.asarray(a), jnp.asarray([target_move], jnp.int32))
    return world, jax.tree.map(np.asarray, out)


def target_at(world):
    return tuple(np.asarray(world.bodies.pos)[T].tolist())


def interior_obstacles(env, bodies):
    """Obstacle cells per episode of a batch of bodies (interior walls)."""
    g = env.grid
    m = np.asarray(bodies.map)
    ys, xs = np.meshgrid(np.arange(1, g.height - 1), np.arange(1, g.width - 1), indexing="ij")
    idx = np.asarray(g.flat(np.stack([xs, ys], -1))).reshape(-1)
    return (m[..., idx] == g.wall).sum(-1)


def test_layout_of_the_world(env):
    agent, target = (g.body for g in env.grid.groups)
    assert env.obs_shape == (7, 7, 5) and env.num_actions == 5 and target.num_actions == 5
    assert agent.moves.tolist() == [[0, -1], [-1, 0], [0, 0], [1, 0], [0, 1]] and agent.noop == STAY
    assert agent.view_side == 7 and target.view_side == 3 and len(agent.attacks) == 0
    assert env.state_shape == (3 * 5 + 81,) and env.pos_extent == 10.0
    default = make("surround")
    cfg = default.cfg
    assert (cfg.map_size, default.max_steps, default.agent_range, default.n_max) == (11, 50, (1, 4), 4)
    assert default.obstacle_range == (0, 10) and default.teams[1].agent_range == (1, 1)
    assert default.learner_team == "agents" and cfg.opponent == "flee" and not Surround.ends_early


def test_adjacent_agent_scores_and_far_one_pays_every_fourth_step(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (4, 5), 1: (1, 1), T: (5, 5)})
    world = s.world
    got = []
    for _ in range(9):
        world, out = step(teams, world)
        got.append(out.rewards[0].tolist())
        assert out.rewards[0].dtype == np.float32 and not out.terminated
    # steps 0-2 away: 0; step 3 (the fourth, t % 4 == 3): -1; again on step 7
    assert got == [[1, 0, 0, 0]] * 3 + [[1, -1, 0, 0]] + [[1, 0, 0, 0]] * 3 + [[1, -1, 0, 0]] + [[1, 0, 0, 0]]
    assert out.info["adjacent"] == 1


def test_score_is_read_after_the_moves(env, teams, base, make_bodies):
    # agent 0 steps next to the target and scores on that step; agent 1 steps away on a fourth step and pays
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (5, 6), T: (5, 5)}, t=3)
    world, out = step(teams, s.world, {0: RIGHT, 1: DOWN})
    assert out.rewards[0].tolist() == [1, -1, 0, 0] and out.info["adjacent"] == 1
    assert tuple(np.asarray(world.bodies.pos)[0]) == (4, 5) and int(world.t) == 4


def test_diagonal_cells_count_only_when_asked(env, teams, base, make_bodies):
    layout = {0: (6, 6), 1: (4, 4), T: (5, 5)}
    _, out = step(teams, craft(env, base, make_bodies, layout, t=3).world)
    assert out.rewards[0].tolist() == [-1, -1, 0, 0] and out.info["adjacent"] == 0
    diag = make("surround", **SMALL, diagonal=True)
    _, out = step(jax.jit(diag.transition_teams), craft(diag, base, make_bodies, layout, t=3).world)
    assert out.rewards[0].tolist() == [1, 1, 0, 0] and out.info["adjacent"] == 2


def test_target_score(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (4, 5), 1: (6, 5), T: (5, 5)})
    _, out = step(teams, s.world)
    assert out.rewards[1].tolist() == [-1] and out.info["target_score"] == -1 and out.info["adjacent"] == 2
    # nobody adjacent: the target loses nothing
    _, out = step(teams, craft(env, base, make_bodies, {0: (1, 1), 1: (9, 9), T: (5, 5)}).world)
    assert out.rewards[1].tolist() == [0] and out.info["target_score"] == 0
    per = make("surround", **SMALL, target_per_agent=True, target_penalty=-0.5)
    _, out = step(jax.jit(per.transition_teams), craft(per, base, make_bodies, {0: (4, 5), 1: (6, 5), T: (5, 5)}).world)
    assert out.info["target_score"] == pytest.approx(-1.0) and out.rewards[1].tolist() == [-1.0]
    # the amounts are options
    odd = make("surround", **SMALL, adjacent_reward=0.5, away_penalty=-2.0, away_every=2)
    s = craft(odd, base, make_bodies, {0: (4, 5), 1: (1, 1), T: (5, 5)}, t=1)
    _, out = step(jax.jit(odd.transition_teams), s.world)
    assert out.rewards[0].tolist() == [0.5, -2.0, 0, 0]


@pytest.mark.parametrize("move", [UP, LEFT, STAY, RIGHT, DOWN])
def test_surrounded_target_cannot_move(env, teams, base, make_bodies, move):
    s = craft(env, base, make_bodies, {**AROUND, T: (5, 5)})
    world, out = step(teams, s.world, target_move=move)
    assert target_at(world) == (5, 5)
    np.testing.assert_array_equal(np.asarray(world.bodies.pos)[:4], list(AROUND.values()))
    assert out.rewards[0].tolist() == [1, 1, 1, 1] and out.info["trapped"] == 1 and out.info["adjacent"] == 4


@pytest.mark.parametrize("opponent", ["flee", "random"])
def test_surrounded_target_stays_under_either_opponent(base, make_bodies, opponent):
    env = make("surround", **SMALL, opponent=opponent)
    transition = jax.jit(env.transition)
    s = craft(env, base, make_bodies, {**AROUND, T: (5, 5)})
    for k in range(6):
        nxt, ts = transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        assert target_at(nxt.world) == (5, 5), k
        assert int(ts.info["trapped"]) == 1
    # a wall corner and two agents trap it too
    s = craft(env, base, make_bodies, {0: (2, 1), 1: (1, 2), T: (1, 1)})
    for k in range(6):
        nxt, ts = transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        assert target_at(nxt.world) == (1, 1) and int(ts.info["trapped"]) == 1, k
    # and obstacles: two obstacle cells and two agents
    s = craft(env, base, make_bodies, {0: (4, 5), 1: (5, 4), T: (5, 5)}, walls=[(6, 5), (5, 6)])
    for k in range(6):
        nxt, ts = transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        assert target_at(nxt.world) == (5, 5) and int(ts.info["trapped"]) == 1, k


def test_flee_escapes_through_the_open_side(base, make_bodies):
    env = make("surround", **SMALL)  # the default opponent flees
    transition = jax.jit(env.transition)
    s = craft(env, base, make_bodies, {0: (4, 5), 2: (5, 4), 3: (5, 6), T: (5, 5)})  # the right side is open
    for k in range(4):
        nxt, ts = transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        assert target_at(nxt.world) == (6, 5), k
        assert int(ts.info["trapped"]) == 0 and ts.reward.tolist() == [0, 0, 0, 0]
    # one agent on the left: the target steps right, away from it
    s = craft(env, base, make_bodies, {0: (4, 5), T: (5, 5)})
    assert all(target_at(transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))[0].world) == (6, 5)
               for k in range(4))
    # nobody in view (view 1: only its four neighbours): it wanders, in all four directions over a few keys
    s = craft(env, base, make_bodies, {0: (1, 1), T: (5, 5)})
    seen = {target_at(transition(jax.random.PRNGKey(k), s, jnp.full(4, STAY))[0].world) for k in range(40)}
    assert {(5, 4), (4, 5), (6, 5), (5, 6)} <= seen


def test_obstacle_counts_drawn_per_episode_within_the_range():
    env = make("surround", n_obstacles=(2, 6))
    states, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 64))
    count = interior_obstacles(env, states.world.bodies)
    assert set(count.tolist()) == {2, 3, 4, 5, 6}
    np.testing.assert_array_equal(count, np.asarray(states.world.n_obstacles))  # distinct cells: exact counts
    state = np.asarray(ts.state)
    np.testing.assert_array_equal(state[:, 15:].sum(1), count)  # the global state's obstacle map
    # every body stands on its own free cell (no obstacle under a body)
    alive = np.asarray(states.world.bodies.alive)
    assert alive[:, 4].all() and (alive.sum(1) == np.asarray(states.world.n_agents) + 1).all()
    for n, k in ((0, 0), (10, 10), ((0, 10), None)):
        env = make("surround", n_obstacles=n)
        states, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 64))
        count = interior_obstacles(env, states.world.bodies)
        np.testing.assert_array_equal(count, np.asarray(states.world.n_obstacles))
        if k is not None:
            assert (count == k).all(), n
        else:
            assert count.min() >= 0 and count.max() <= 10 and len(set(count.tolist())) > 5


def test_agent_counts_drawn_per_episode_and_inactive_slots_get_nothing(base, make_bodies):
    env = make("surround")
    states, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 64))
    active = np.asarray(ts.active)
    assert set(active.sum(1).tolist()) == {1, 2, 3, 4}
    np.testing.assert_array_equal(active.sum(1), np.asarray(states.world.n_agents))
    assert (np.sort(active, 1)[:, ::-1] == active).all()  # the first slots hold the agents
    # inactive slots: zero reward, also on a fourth step, whatever they "do"
    s = craft(env, base, make_bodies, {0: (1, 1), T: (5, 5)}, t=3)
    nxt, ts = jax.jit(env.transition)(jax.random.PRNGKey(0), s, jnp.asarray([STAY, RIGHT, DOWN, UP]))
    assert ts.reward.tolist() == [-1, 0, 0, 0]
    view = env.observe(nxt)
    assert np.asarray(view.active).tolist() == [True, False, False, False]
    assert (np.asarray(view.obs)[1:] == 0).all() and (np.asarray(view.action_mask)[1:].sum(1) == 1).all()


def test_global_state(env, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (4, 5), 1: (9, 1), T: (5, 5)}, walls=[(2, 3), (7, 7)])
    state = np.asarray(env.observe(s).state)
    assert state.dtype == np.float32 and state.shape == env.state_shape
    slots = state[:15].reshape(5, 3)
    np.testing.assert_allclose(slots[0], [1, 0.4, 0.5])
    np.testing.assert_allclose(slots[1], [1, 0.9, 0.1])
    np.testing.assert_allclose(slots[T], [1, 0.5, 0.5])
    assert (slots[2:4] == 0).all()
    obstacles = state[15:].reshape(9, 9)  # interior cells, row-major: (x, y) at [y - 1, x - 1]
    assert obstacles.sum() == 2 and obstacles[2, 1] == 1 and obstacles[6, 6] == 1
    target = make("surround", **SMALL, learner_team="target", opponent="random")
    np.testing.assert_array_equal(np.asarray(target.observe(s).state), state)  # the same either way


def test_target_can_learn(base, make_bodies):
    env = make("surround", **SMALL, learner_team="target", opponent="random")
    assert env.n_max == 1 and env.obs_shape == (3, 3, 5) and env.num_actions == 5 and env.agent_range == (1, 1)
    state, ts = jax.jit(env.reset)(jax.random.PRNGKey(5))
    assert ts.obs.shape == (1, 3, 3, 5) and np.asarray(ts.active).tolist() == [True]
    _, ts = jax.jit(env.step)(jax.random.PRNGKey(6), state, jnp.asarray([STAY], jnp.int32))
    assert ts.reward.shape == (1,) and float(ts.reward[0]) == float(ts.info["target_score"])
    with pytest.raises(ValueError, match="drives the target"):
        make("surround", learner_team="target")  # the default "flee" drives the target


@pytest.mark.parametrize("bad,match", [
    (dict(n_agents=5), "exceeds n_max"),
    (dict(n_agents=(0, 3)), "lo <= hi"),
    (dict(n_obstacles=-1), "0 <= lo"),
    (dict(n_obstacles=(6, 3)), "0 <= lo"),
    (dict(n_obstacles=2.5), "n_obstacles"),
    (dict(n_obstacles=(0, 81)), "n_obstacles"),
    (dict(n_obstacles=40), "too small"),
    (dict(map_size=2), "map_size"),
    (dict(max_steps=0), "max_steps"),
    (dict(away_every=0), "away_every"),
    (dict(learner_team="wolves"), "learner_team"),
    (dict(opponent="chase"), "opponent"),
    (dict(walls=0.1), "unknown option"),
])
def test_bad_configs_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        make("surround", **bad)


def test_greedy_episodes_sum_the_target_score_per_episode():
    """``greedy_episodes`` reports every episode's metric sums beside its return. With one agent fined on every
    step (``away_every=1``) an episode's return is ``2 * adjacent - max_steps`` and the target's score is
    ``-adjacent``: the three numbers of each episode must agree."""
    from jaxmarl_lab.learners.evaluate import greedy_episodes, greedy_returns

    env = make("surround", n_agents=1, n_max=1, n_obstacles=0, away_every=1, max_steps=30)

    def act(ts, key, carry, first):  # random moves
        return jax.random.randint(key, ts.obs.shape[:2], 0, 5), carry

    key = jax.random.PRNGKey(3)
    stats = {k: np.asarray(v) for k, v in greedy_episodes(env, act, key, 256).items()}
    assert {"return", "adjacent", "target_score", "trapped"} <= set(stats)
    assert stats["adjacent"].sum() > 0  # some episodes caught the target for a while
    np.testing.assert_allclose(stats["target_score"], -stats["adjacent"])
    np.testing.assert_allclose(stats["return"], 2 * stats["adjacent"] - 30)
    np.testing.assert_allclose(np.asarray(greedy_returns(env, act, key, 256)), stats["return"])

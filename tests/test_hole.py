"""The hole world's rules on hand-built layouts, and its drawn episodes.

A 10 x 10 map (an 8 x 8 board inside the wall border) with the hole at its centre cell (5, 5).
Agents are 1x1 with 4 moves (0 up, 1 down, 2 left, 3 right; no "stay"). A hand-built state is
``env.init_state``'s with its agents, balls and loads replaced; only the agents it places are active.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make
from envs_jax.render import frame

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
HOLE = (5, 5)


@pytest.fixture(scope="module")
def env():
    return make("hole", map_size=10, n_agents=(1, 4), n_max=4, n_balls=(1, 6), max_steps=30)


@pytest.fixture(scope="module")
def transition(env):
    return jax.jit(env.transition)


def craft(env, make_bodies, pos, balls=(), carrying=None, n_balls=None, t=0):
    """Agents at ``pos`` ``{slot: (x, y)}``, balls at ``balls``, loads ``carrying`` ``{slot: balls}``; the episode
    has ``n_balls`` balls (default: those on the board plus those carried) and is at step ``t``."""
    g = env.grid
    state = env.init_state(jax.random.PRNGKey(0))
    kinds = g.mark(jnp.asarray(g.base_kinds()), jnp.asarray(np.asarray(balls, np.int32).reshape(-1, 2)), "ball")
    load = np.zeros(g.n, np.int32)
    for s, v in (carrying or {}).items():
        load[s] = v
    total = len(balls) + int(load.sum()) if n_balls is None else n_balls
    return state.replace(bodies=make_bodies(g, pos, None, [HOLE]).replace(kinds=kinds), carrying=jnp.asarray(load),
                         n_agents=jnp.asarray(len(pos), jnp.int32), n_balls=jnp.asarray(total, jnp.int32),
                         in_hole=jnp.zeros((), jnp.int32), t=jnp.asarray(t, jnp.int32))


def step(transition, state, moves):
    a = np.zeros(4, np.int32)
    for s, v in moves.items():
        a[s] = v
    state, out = transition(jax.random.PRNGKey(0), state, jnp.asarray(a))
    return state, out, np.asarray(out.reward)


def balls_on(env, state) -> set[tuple[int, int]]:
    ys, xs = np.nonzero(np.asarray(env.grid.kind_cells(state.bodies.kinds, "ball")))
    return set(zip(xs.tolist(), ys.tolist(), strict=True))


def test_layout_of_the_world():
    env = make("hole")
    assert (env.cfg.map_size, env.max_steps, env.agent_range, env.n_max, env.ball_range) == (22, 500, (6, 6), 6,
                                                                                             (10, 10))
    assert tuple(env.hole) == (11, 11) and env.num_actions == 4
    assert env.obs_shape == (20, 20, 4) and env.obs_channels == ("agent", "ball", "empty", "balls_left")
    assert env.state_shape == (3 * 6 + 6 + 400,) and env.ends_early


def test_an_empty_agent_picks_up_a_ball_and_a_full_one_walks_over_it(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (2, 2), 1: (2, 4)}, balls=[(3, 2), (3, 4)], carrying={1: 1})
    state, out, r = step(transition, state, {0: RIGHT, 1: RIGHT})
    np.testing.assert_allclose(r[:2], [1.0, -0.1], rtol=1e-6)  # the pick-up, then a plain move
    assert np.asarray(state.carrying)[:2].tolist() == [1, 1] and balls_on(env, state) == {(3, 4)}
    assert np.asarray(state.bodies.pos)[:2].tolist() == [[3, 2], [3, 4]]  # both moved
    assert int(out.info["conflicts"]) == 0 and not bool(out.terminated)


def test_a_carrying_agent_pushes_into_the_hole_from_a_neighbour_and_stays(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 5), 1: (1, 1)}, balls=[(7, 7)], carrying={0: 1})
    state, out, r = step(transition, state, {0: RIGHT, 1: UP})  # slot 1 bumps the border
    np.testing.assert_allclose(r[:2], [5.0, -0.1], rtol=1e-6)
    assert np.asarray(state.carrying)[0] == 0 and np.asarray(state.bodies.pos)[0].tolist() == [4, 5]
    assert int(state.in_hole) == 1 and int(out.info["in_hole"]) == 1 and not bool(out.terminated)


def test_an_empty_agent_at_the_hole_pushes_nothing_and_is_no_conflict(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 5), 1: (6, 5)}, carrying={1: 1}, n_balls=3)
    state, out, r = step(transition, state, {0: RIGHT, 1: LEFT})
    np.testing.assert_allclose(r[:2], [-0.1, 5.0], rtol=1e-6)
    assert int(out.info["hole_conflicts"]) == 0 and int(state.in_hole) == 1


def test_two_carrying_agents_at_the_hole_conflict_and_nobody_pushes(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 5), 1: (6, 5), 2: (5, 4)}, carrying={0: 1, 1: 1, 2: 1}, n_balls=4)
    state, out, r = step(transition, state, {0: RIGHT, 1: LEFT, 2: UP})  # slot 2 walks away from the hole
    np.testing.assert_allclose(r[:3], [-5.1, -5.1, -0.1], rtol=1e-6)  # the conflict on top of the move's cost
    assert np.asarray(state.carrying)[:3].tolist() == [1, 1, 1] and int(state.in_hole) == 0
    assert (int(out.info["hole_conflicts"]), int(out.info["ball_conflicts"]), int(out.info["conflicts"])) == (1, 0, 1)


def test_two_agents_on_one_ball_conflict_and_the_lowest_slot_takes_it(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (2, 2), 1: (4, 2), 2: (2, 7), 3: (4, 7)}, balls=[(3, 2), (3, 7)],
                  carrying={3: 1})
    state, out, r = step(transition, state, {0: RIGHT, 1: LEFT, 2: RIGHT, 3: LEFT})
    # (3, 2): two empty agents, a conflict; (3, 7): slot 3 is full, so slot 2 takes its ball in peace
    np.testing.assert_allclose(r, [1.0 - 5.0, -0.1 - 5.0, 1.0, -0.1], rtol=1e-6)
    assert np.asarray(state.carrying).tolist() == [1, 0, 1, 1] and balls_on(env, state) == set()
    assert np.asarray(state.bodies.pos)[:2].tolist() == [[3, 2], [4, 2]]  # the engine's winner moved in
    assert (int(out.info["ball_conflicts"]), int(out.info["conflicts"])) == (1, 1)


def test_the_episode_ends_with_the_last_ball_in_the_hole_or_at_the_time_limit(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (5, 6)}, carrying={0: 1})
    _, out, r = step(transition, state, {0: UP})
    assert bool(out.terminated) and r[0] == pytest.approx(5.0)
    state = craft(env, make_bodies, {0: (1, 1)}, balls=[(7, 7)], t=env.max_steps - 1)
    _, out, _ = step(transition, state, {0: UP})
    assert bool(out.truncated) and not bool(out.terminated)


def test_the_view_is_the_board_masked_to_the_square_of_radius_v(env, make_bodies):
    state = craft(env, make_bodies, {0: (3, 3), 1: (7, 7)}, balls=[(4, 4), (1, 8), (8, 1)], carrying={1: 1},
                  n_balls=5)
    obs = np.asarray(env.observe(state).obs)
    assert obs.shape == (4, 8, 8, 4)
    ch = {c: env.channel(c) for c in env.obs_channels}
    seen = obs[0, ..., :3].max(-1) > 0  # the board cells in agent 0's view: board (x, y) = map (x, y) - 1
    ys, xs = np.nonzero(seen)
    assert seen.sum() == 25 and (xs.min(), xs.max(), ys.min(), ys.max()) == (0, 4, 0, 4)
    assert obs[0, 3, 3, ch["ball"]] == 255 and obs[0, 2, 2, ch["agent"]] == 255 and obs[0, 0, 0, ch["empty"]] == 255
    assert obs[0, ..., ch["ball"]].sum() == 255  # the balls at (1, 8) and (8, 1) are out of sight
    assert (obs[0, ..., ch["balls_left"]] == round(255 * 3 / 5)).all()  # 3 balls on the board of 5
    assert obs[1, 6, 6, ch["agent"]] == 255 and obs[1, ..., ch["ball"]].sum() == 0  # itself, and no ball near
    assert (obs[2:] == 0).all()  # inactive slots see nothing


def test_drawn_episodes_put_nobody_on_a_ball_or_the_hole():
    env = make("hole", n_agents=(2, 6), n_balls=(5, 10))
    states = jax.jit(jax.vmap(env.init_state))(jax.random.split(jax.random.PRNGKey(1), 64))
    g = env.grid
    balls = np.asarray(jax.vmap(lambda k: g.kind_cells(k, "ball"))(states.bodies.kinds))
    n_balls = np.asarray(states.n_balls)
    assert (balls.sum((1, 2)) == n_balls).all() and set(n_balls.tolist()) <= set(range(5, 11))
    assert not balls[:, 11, 11].any()  # never on the hole
    pos, alive = np.asarray(states.bodies.pos), np.asarray(states.bodies.alive)
    assert (alive.sum(1) == np.asarray(states.n_agents)).all()
    for i in range(64):
        for x, y in pos[i][alive[i]]:
            assert not balls[i, y, x] and (x, y) != (11, 11)
    codes = np.asarray(jax.vmap(g.unpad)(states.bodies.map))
    assert (codes[:, 11, 11] == g.wall).all()  # the hole blocks moves


def test_bad_configs_are_rejected():
    with pytest.raises(ValueError, match="hole must be"):
        make("hole", hole=(1, 5))
    with pytest.raises(ValueError, match="need more cells"):
        make("hole", map_size=6, n_balls=14)
    with pytest.raises(ValueError, match="capacity"):
        make("hole", capacity=0)


def test_frames_draw_the_balls(env, make_bodies):
    state = craft(env, make_bodies, {0: (2, 2)}, balls=[(6, 6)])
    img = frame(env, state, cell=4)
    assert img.shape == (40, 40, 3) and len({tuple(p) for p in img[26, 26:28]}) == 1
    assert tuple(img[26, 26]) != tuple(img[14, 14])  # a ball's cell differs from plain floor


def test_observe_load_adds_the_agents_own_load_as_a_channel(make_bodies):
    env = make("hole", map_size=10, n_agents=(1, 4), n_max=4, n_balls=(1, 6), observe_load=True)
    state = craft(env, make_bodies, {0: (3, 3), 1: (7, 7)}, balls=[(4, 4)], carrying={1: 1})
    obs = np.asarray(env.observe(state).obs)
    assert env.obs_channels[-1] == "load" and obs.shape == (4, 8, 8, 5)
    assert (obs[0, ..., -1] == 0).all() and (obs[1, ..., -1] == 255).all() and (obs[2:] == 0).all()

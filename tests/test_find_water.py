"""Find-water's rules: the areas of a drawn episode, and drinking on hand-built layouts.

The default 11 x 11 map (a 9 x 9 interior): rows 1-3 are the start area, 4-6 the obstacle
area, 7-9 the water area. Agents are 1x1 with 5 moves (0 up, 1 left, 2 stay, 3 right, 4 down).
A hand-built state is ``env.reset``'s with its bodies and water sources replaced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make
from envs_jax.find_water import FindWater

UP, LEFT, STAY, RIGHT, DOWN = 0, 1, 2, 3, 4


@pytest.fixture(scope="module")
def env():
    return make("find_water", n_agents=(1, 3), n_max=3, n_obstacles=0)


@pytest.fixture(scope="module")
def transition(env):
    return jax.jit(env.transition)


def craft(env, make_bodies, pos, sources, walls=()):
    """A state with agents at ``pos`` ``{slot: (x, y)}``, water at ``sources`` and obstacles at ``walls``."""
    g = env.grid
    state = env.init_state(jax.random.PRNGKey(0))
    kinds = g.mark(jnp.asarray(g.base_kinds()), jnp.asarray(np.asarray(sources, np.int32).reshape(-1, 2)), "water")
    bodies = make_bodies(g, pos, None, walls).replace(kinds=kinds)
    return state.replace(bodies=bodies, n_agents=jnp.asarray(len(pos), jnp.int32),
                         n_sources=jnp.asarray(len(sources), jnp.int32), t=jnp.zeros((), jnp.int32))


def run(transition, state, moves, n=1):
    """``n`` steps of the agents' ``moves`` ``{slot: action}`` (the others stay): rewards and drinking per step."""
    a = np.full(3, STAY, np.int32)
    for s, v in moves.items():
        a[s] = v
    rewards, drinking = [], []
    for i in range(n):
        state, step = transition(jax.random.PRNGKey(i), state, jnp.asarray(a))
        rewards.append(np.asarray(step.reward).tolist())
        drinking.append(int(step.info["drinking"]))
    return state, rewards, drinking


def test_layout_of_the_world():
    env = make("find_water")
    cfg = env.cfg
    assert (cfg.map_size, env.max_steps, env.agent_range, env.n_max, env.obstacle_range) == (11, 50, (1, 5), 5, (0, 14))
    assert env.obs_shape == (7, 7, 4) and env.obs_channels == ("wall", "own_presence", "own_hp", "water")
    assert env.state_shape == (3 * 5 + 2 * 81,) and env.num_actions == 5 and env.noop == STAY
    assert env.source_range is None and not FindWater.ends_early
    rows = {k: sorted(set(np.nonzero(v.any(1))[0].tolist()) - {0, 10}) for k, v in env.areas.items()}
    assert rows == {"start": [1, 2, 3], "obstacles": [4, 5, 6], "water": [7, 8, 9]}


def test_every_drawn_episode_keeps_its_areas():
    env = make("find_water")
    g = env.grid
    states = jax.jit(jax.vmap(env.init_state))(jax.random.split(jax.random.PRNGKey(3), 400))
    maps = np.asarray(jax.vmap(g.unpad)(states.bodies.map))
    water = np.asarray(jax.vmap(lambda k: g.kind_cells(k, "water"))(states.bodies.kinds))
    n, n_src, n_obs = (np.asarray(x) for x in (states.n_agents, states.n_sources, states.n_obstacles))
    alive, pos = np.asarray(states.bodies.alive), np.asarray(states.bodies.pos)
    assert (n_src == n).all() and (alive.sum(1) == n).all()  # as many sources as agents, every agent placed
    assert sorted(set(n.tolist())) == [1, 2, 3, 4, 5] and sorted(set(n_obs.tolist())) == list(range(15))
    assert (pos[alive][:, 1] <= 3).all() and (pos[alive][:, 1] >= 1).all()  # agents in the start area
    assert (water.sum((1, 2)) == n_src).all() and not water[:, :7].any()  # distinct sources in the water area
    obstacles = maps[:, 1:-1, 1:-1] == g.wall
    assert (obstacles.sum((1, 2)) == n_obs).all() and not obstacles[:, :3].any() and not obstacles[:, 6:].any()


def test_drinking_on_a_source_scores_every_step(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 6)}, [(4, 7)])
    state, rewards, drinking = run(transition, state, {0: DOWN}, n=1)
    assert rewards == [[1, 0, 0]] and drinking == [1]
    state, rewards, drinking = run(transition, state, {0: STAY}, n=3)
    assert rewards == [[1, 0, 0]] * 3 and drinking == [1] * 3
    _, rewards, drinking = run(transition, state, {0: RIGHT}, n=1)  # off the source
    assert rewards == [[0, 0, 0]] and drinking == [0]


def test_a_source_serves_one_agent_at_a_time(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 7), 1: (5, 7)}, [(4, 7)])
    _, rewards, _ = run(transition, state, {1: LEFT}, n=2)  # the source is taken: the move fails
    assert rewards == [[1, 0, 0]] * 2
    state = craft(env, make_bodies, {0: (3, 7), 1: (5, 7)}, [(4, 7)])
    state, rewards, _ = run(transition, state, {0: RIGHT, 1: LEFT}, n=1)  # contested: the lowest slot wins
    assert rewards == [[1, 0, 0]] and np.asarray(state.bodies.pos)[:2].tolist() == [[4, 7], [5, 7]]
    state = craft(env, make_bodies, {0: (3, 7), 1: (5, 7)}, [(3, 7), (5, 7)])
    _, rewards, drinking = run(transition, state, {}, n=1)  # one each: the team drinks fully
    assert rewards == [[1, 1, 0]] and drinking == [2]


def test_obstacles_block_and_the_view_shows_water(env, transition, make_bodies):
    state = craft(env, make_bodies, {0: (4, 5)}, [(4, 7)], walls=[(4, 6)])
    _, rewards, _ = run(transition, state, {0: DOWN}, n=2)
    assert rewards == [[0, 0, 0]] * 2  # the obstacle holds it back
    view = np.asarray(env.observe(state).obs)[0]  # 7 x 7, the eye at (3, 3)
    water, wall = view[..., 3], view[..., 0]
    assert water[5, 3] == 255 and water.sum() == 255 and wall[4, 3] == 255
    glob = np.asarray(env.observe(state).state)
    cells = glob[9:]  # 3 slots x (x, y, active), then 81 obstacle flags, then 81 water flags
    assert cells[:81].reshape(9, 9)[5, 3] == 1 and cells[:81].sum() == 1  # (4, 6): interior row 5, column 3
    assert cells[81:].reshape(9, 9)[6, 3] == 1 and cells[81:].sum() == 1
    assert np.allclose(glob[:3], [0.4, 0.5, 1.0]) and (glob[3:9] == 0).all()


def test_the_shortest_walk_earns_the_optimum(transition, make_bodies):
    """One agent, no obstacles: walking straight to the source and staying there earns ``max_steps - d + 1`` for a
    source ``d`` steps away (it drinks on the step it arrives)."""
    env = make("find_water", n_agents=1, n_max=3, n_obstacles=0)
    step = jax.jit(env.transition)
    state = craft(env, make_bodies, {0: (2, 1)}, [(6, 8)])
    total = 0.0
    for t in range(env.max_steps):
        x, y = np.asarray(state.bodies.pos)[0]
        a = RIGHT if x < 6 else DOWN if y < 8 else STAY
        state, s = step(jax.random.PRNGKey(t), state, jnp.asarray([a, STAY, STAY], jnp.int32))
        total += float(s.reward[0])
    assert total == env.max_steps - (4 + 7) + 1


def test_n_sources_can_be_set_and_bad_layouts_are_refused():
    env = make("find_water", n_sources=2)
    states = jax.jit(jax.vmap(env.init_state))(jax.random.split(jax.random.PRNGKey(0), 50))
    water = jax.jit(jax.vmap(lambda k: env.grid.kind_cells(k, "water")))(states.bodies.kinds)
    assert (np.asarray(water).sum((1, 2)) == 2).all() and (np.asarray(states.n_sources) == 2).all()
    with pytest.raises(ValueError, match="leave no obstacle area"):
        make("find_water", start_rows=5, water_rows=4)
    with pytest.raises(ValueError, match="n_obstacles needs 28 cells, its area has 3 x 9"):
        make("find_water", n_obstacles=28)
    with pytest.raises(ValueError, match="n_max needs 10 cells, its area has 1 x 9"):
        make("find_water", start_rows=1, n_max=10, n_agents=2)
    with pytest.raises(ValueError, match="n_sources"):
        make("find_water", n_sources=(0, 2))


def test_frames_draw_the_water(env, make_bodies):
    from envs_jax.render import EMPTY, KIND_PALETTE, frame

    img = frame(env, craft(env, make_bodies, {0: (4, 6)}, [(4, 7), (5, 7)]), cell=4)
    assert img[7 * 4 + 1, 4 * 4 + 1].tolist() == list(KIND_PALETTE[0]) == img[7 * 4 + 1, 5 * 4 + 1].tolist()
    assert img[8 * 4 + 1, 4 * 4 + 1].tolist() == list(EMPTY)


def test_episode_draws_are_the_counts_of_the_evaluated_episodes():
    """``episode_draws`` reads the counts of the very episodes ``greedy_returns`` plays from a key."""
    from envs_jax.wrappers import AutoReset, EpisodeStats
    from jaxmarl_lab.learners.evaluate import episode_draws

    env = make("find_water")
    key = jax.random.key(5)
    draws = episode_draws(env, key, 64, ("n_agents", "n_obstacles"))
    states, ts = jax.jit(jax.vmap(EpisodeStats(AutoReset(env)).reset))(jax.random.split(key, 64))
    assert np.asarray(draws["n_agents"]).tolist() == np.asarray(ts.active.sum(1)).tolist()
    assert np.asarray(draws["n_obstacles"]).tolist() == np.asarray(states.inner.n_obstacles).tolist()
    assert len(set(np.asarray(draws["n_obstacles"]).tolist())) > 5

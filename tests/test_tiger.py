"""Cooperative Tiger's rules on hand-built layouts (small map, no random walls).

A state is ``env.reset``'s with ``world.bodies`` replaced by hand-painted bodies (conftest's
``make_bodies``); both teams act through ``env.transition_teams`` (whose ``rewards`` are the
tigers', then the deer's). Tigers are 1x1 with attack range 1: actions 0-4 are the moves
(2 is "stay"), 5-8 attack the cell above, left, right and below. Slots: tigers 0-3, deer 4-6.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make

WORLD = "tiger"  # conftest's env, teams and base fixtures build it with SMALL
SMALL = dict(map_size=12, n_tigers=3, n_max=4, n_deer=2, n_max_deer=3, walls=0.0, max_steps=50)
STAY, UP, LEFT, RIGHT, DOWN = 2, 5, 6, 7, 8  # tiger actions (UP..DOWN attack that neighbour)
D0, D1 = 4, 5  # the first deer slots


def craft(env, base, make_bodies, pos, hp=None, walls=()):
    """``base`` (a Match) with bodies at ``pos`` ``{slot: (x, y)}`` and hp ``{slot: hp}`` (others at max)."""
    bodies = make_bodies(env.grid, pos, hp, walls)
    n_t = sum(s < D0 for s in pos)
    world = base.world.replace(bodies=bodies, n_tigers=jnp.asarray(n_t, jnp.int32),
                               n_deer=jnp.asarray(len(pos) - n_t, jnp.int32), t=jnp.zeros((), jnp.int32))
    return base.replace(world=world)


def step(env, teams, state, tiger_moves, deer_moves=None, key=1):
    g = env.grid
    t = np.full(g.groups[0].size, STAY, np.int32)
    d = np.full(g.groups[1].size, g.groups[1].body.noop, np.int32)
    for s, a in tiger_moves.items():
        t[s] = a
    for s, a in (deer_moves or {}).items():
        d[s - D0] = a
    world, out = teams(jax.random.PRNGKey(key), state.world, jnp.asarray(t), jnp.asarray(d))
    return world, jax.tree.map(np.asarray, out)


def test_layout_of_the_world(env):
    tiger, deer = (g.body for g in env.grid.groups)
    assert env.obs_shape == (9, 9, 5) and env.num_actions == 9 and deer.num_actions == 5
    assert tiger.attacks.tolist() == [[0, -1], [-1, 0], [1, 0], [0, 1]] and tiger.noop == STAY
    assert (tiger.hp, tiger.damage, tiger.step_recover, deer.hp, deer.step_recover) == (8, 1, 0, 5, 0.2)
    assert env.state_shape == (4 * 7,) and env.pos_extent == 11.0
    default = make("tiger")
    assert (default.cfg.map_size, default.max_steps, default.agent_range, default.n_max) == (50, 200, (8, 20), 20)


def test_two_tigers_on_one_deer_both_score(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (5, 5), 2: (8, 8), D0: (4, 5), D1: (9, 2)})
    world, out = step(env, teams, s, {0: RIGHT, 1: LEFT})
    np.testing.assert_allclose(out.rewards[0], [1, 1, 0, 0])
    hp = np.asarray(world.bodies.hp)
    assert hp[D0] == pytest.approx(5 - 2 + 0.2) and hp[D1] == 5.0  # two hits, then the deer recovers 0.2
    assert out.info["joint_hits"] == 2 and out.info["lone_hits"] == 0 and out.info["misses"] == 0
    np.testing.assert_allclose(out.rewards[1], [-0.2, 0, 0], atol=1e-6)  # the deer's own reward: -0.1 per attack
    assert out.rewards[0].dtype == np.float32 and out.rewards[1].dtype == np.float32
    assert not out.terminated and not out.truncated


def test_lone_hit_scores_nothing_but_hurts(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (8, 8), D0: (4, 5), D1: (9, 2)})
    world, out = step(env, teams, s, {0: RIGHT, 1: UP})  # tiger 1 attacks an empty cell
    np.testing.assert_allclose(out.rewards[0], [0, 0, 0, 0])
    assert float(world.bodies.hp[D0]) == pytest.approx(5 - 1 + 0.2)
    assert out.info["lone_hits"] == 1 and out.info["joint_hits"] == 0 and out.info["misses"] == 1
    # two tigers hitting two different deer are two lone hits
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (6, 2), D0: (4, 5), D1: (6, 3)})
    world, out = step(env, teams, s, {0: RIGHT, 1: DOWN})
    np.testing.assert_allclose(out.rewards[0], 0)
    assert out.info["lone_hits"] == 2 and out.info["joint_hits"] == 0


def test_attacks_on_walls_and_tigers_miss(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (1, 1), 1: (2, 1), D0: (5, 5)})
    world, out = step(env, teams, s, {0: RIGHT, 1: UP})  # a tiger, the border wall
    assert out.info["misses"] == 2 and out.info["lone_hits"] == 0
    np.testing.assert_allclose(out.rewards[0], 0)
    assert float(world.bodies.hp[0]) == 8.0 and float(world.bodies.hp[1]) == 8.0  # tigers cannot hurt tigers
    cost = make("tiger", **SMALL, attack_penalty=-0.2)  # every attack pays the penalty, hits included
    s = craft(cost, base, make_bodies, {0: (1, 1), 1: (5, 4), D0: (5, 5)})
    _, out = step(cost, jax.jit(cost.transition_teams), s, {0: RIGHT, 1: DOWN})
    np.testing.assert_allclose(out.rewards[0], [-0.2, -0.2, 0, 0], atol=1e-6)


def test_three_tigers_on_one_deer(env, teams, base, make_bodies):
    layout = {0: (3, 5), 1: (5, 5), 2: (4, 4), D0: (4, 5)}
    acts = {0: RIGHT, 1: LEFT, 2: DOWN}
    world, out = step(env, teams, craft(env, base, make_bodies, layout), acts)
    np.testing.assert_allclose(out.rewards[0], [1, 1, 1, 0])  # +1 each, however many join
    assert float(world.bodies.hp[D0]) == pytest.approx(5 - 3 + 0.2) and out.info["joint_hits"] == 3
    mag = make("tiger", **SMALL, per_partner=True)  # MAgent tiger_deer_v4: k - 1 each
    _, out = step(mag, jax.jit(mag.transition_teams), craft(mag, base, make_bodies, layout), acts)
    np.testing.assert_allclose(out.rewards[0], [2, 2, 2, 0])


def test_deer_recovers_up_to_its_max_hp(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (1, 1), D0: (4, 5), D1: (8, 8), 6: (2, 9)}, hp={D0: 4.9, D1: 2.0, 6: 5.0})
    world, out = step(env, teams, s, {})
    hp = np.asarray(world.bodies.hp)
    assert hp[D0] == pytest.approx(5.0) and hp[D1] == pytest.approx(2.2) and hp[6] == 5.0
    assert hp[0] == 8.0  # tigers do not recover (nor starve) by default
    for _ in range(3):
        world, out = teams(jax.random.PRNGKey(2), world, jnp.full(4, STAY), jnp.full(3, 2))
    assert float(world.bodies.hp[D1]) == pytest.approx(2.8) and float(world.bodies.hp[D0]) == 5.0


def test_deer_dies_below_zero_and_leaves(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (7, 2), D0: (4, 5), D1: (7, 3)}, hp={D0: 0.0, D1: 1.0})
    world, out = step(env, teams, s, {0: RIGHT, 1: DOWN})
    # D0 at hp 0 takes a hit: -1 < 0, dead; D1 at hp 1 reaches 0 (not below): alive, then recovers
    alive = np.asarray(world.bodies.alive)
    assert not alive[D0] and alive[D1]
    assert float(world.bodies.hp[D1]) == pytest.approx(0.2)
    assert out.info["deer_killed"] == 1 and not out.terminated
    np.testing.assert_allclose(out.rewards[1], [-1.1, -0.1, 0], atol=1e-6)  # the dying deer: hit and death
    g = env.grid
    assert int(np.asarray(world.bodies.map)[int(g.flat(np.array([4, 5])))]) == g.empty  # gone from the map
    view = env.observe_team(world, 1)  # the deer team: the dead deer is inactive, noop only
    assert np.asarray(view.active).tolist() == [False, True, False]
    mask = np.asarray(view.action_mask)
    assert mask[0].tolist() == [False, False, True, False, False] and mask[1].all()
    assert (np.asarray(view.obs)[0] == 0).all()
    state = np.asarray(env.observe(s.replace(world=world)).state).reshape(-1, 4)
    assert (state[D0] == 0).all() and state[D1, 0] == 1
    # the empty cell can no longer be hit: a miss
    world2, out = step(env, teams, s.replace(world=world), {0: RIGHT})
    assert out.info["misses"] == 1 and out.info["lone_hits"] == 0 and out.info["deer_killed"] == 0
    np.testing.assert_allclose(out.rewards[0], 0)
    np.testing.assert_allclose(out.rewards[1], 0)  # a dead deer gets nothing
    assert float(world2.bodies.hp[D1]) == pytest.approx(0.4)
    # the last deer dies (hp 0.4 - 1 < 0): no deer left, the episode terminates
    _, out = step(env, teams, s.replace(world=world2), {1: DOWN})
    assert out.info["deer_killed"] == 1 and out.terminated and not out.truncated


def test_joint_kill_pays_unless_reward_on_kill_is_off(env, teams, base, make_bodies):
    layout, hp = {0: (3, 5), 1: (5, 5), D0: (4, 5), D1: (9, 9)}, {D0: 1.0}
    world, out = step(env, teams, craft(env, base, make_bodies, layout, hp), {0: RIGHT, 1: LEFT})
    assert not bool(world.bodies.alive[D0]) and out.info["deer_killed"] == 1
    np.testing.assert_allclose(out.rewards[0], [1, 1, 0, 0])
    mag = make("tiger", **SMALL, reward_on_kill=False)  # as MAgent: a joint attack that kills scores 0
    _, out = step(mag, jax.jit(mag.transition_teams), craft(mag, base, make_bodies, layout, hp), {0: RIGHT, 1: LEFT})
    np.testing.assert_allclose(out.rewards[0], 0)
    assert out.info["joint_hits"] == 2


def test_starving_tigers_and_kill_supply(base, make_bodies):
    env = make("tiger", **SMALL, tiger_recover=-0.1, tiger_hp=10.0)  # MAgent's tigers
    teams = jax.jit(env.transition_teams)
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (8, 8), D0: (4, 5), D1: (1, 1)}, hp={0: 2.0, 1: 0.05, D0: 0.5})
    world, out = step(env, teams, s, {0: RIGHT})
    hp, alive = np.asarray(world.bodies.hp), np.asarray(world.bodies.alive)
    assert hp[0] == pytest.approx(2.0 + 8 - 0.1)  # the killer eats (kill_supply 8), then starves 0.1
    assert not alive[1] and out.info["tigers_died"] == 1 and out.info["deer_killed"] == 1
    assert np.asarray(env.observe(s.replace(world=world)).active).tolist() == [True, False, False, False]


def test_inactive_tigers_get_nothing(env, teams, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (3, 5), D0: (4, 5)})  # tigers 1-3 inactive; they "attack" anyway
    world, out = step(env, teams, s, {0: RIGHT, 1: LEFT, 2: UP, 3: DOWN})
    np.testing.assert_allclose(out.rewards[0], 0)
    assert out.info["misses"] == 0 and out.info["lone_hits"] == 1
    view = env.observe(s)
    assert np.asarray(view.active).tolist() == [True, False, False, False]
    assert (np.asarray(view.action_mask)[1:].sum(1) == 1).all() and np.asarray(view.action_mask)[1:, STAY].all()


def test_global_state(env, base, make_bodies):
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (11 - 1, 1), D0: (4, 5)}, hp={D0: 2.5})
    view = env.observe(s)
    state = np.asarray(view.state).reshape(-1, 4)
    np.testing.assert_allclose(state[0], [1, 3 / 11, 5 / 11, 1])
    np.testing.assert_allclose(state[1], [1, 10 / 11, 1 / 11, 1])
    np.testing.assert_allclose(state[D0], [1, 4 / 11, 5 / 11, 0.5])
    assert (state[[2, 3, 5, 6]] == 0).all()
    deer = make("tiger", **SMALL, learner_team="deer")
    np.testing.assert_array_equal(np.asarray(deer.observe(s).state), np.asarray(view.state))  # the same either way


# ----------------------------------------------------------------------------- opponents and teams
@pytest.mark.parametrize("tiger_at,expect", [((3, 5), (5, 5)), ((4, 4), (4, 6)), ((5, 5), (3, 5))])
def test_flee_moves_away_from_tigers_in_view(base, make_bodies, tiger_at, expect):
    env = make("tiger", **SMALL, opponent="flee")
    s = craft(env, base, make_bodies, {0: tiger_at, D0: (4, 5), D1: (9, 9)})
    step_fn = jax.jit(env.transition)
    for k in range(4):
        nxt, _ = step_fn(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        assert tuple(np.asarray(nxt.world.bodies.pos)[D0]) == expect, k


def test_flee_avoids_taken_cells_and_wanders_when_alone(base, make_bodies):
    env = make("tiger", **SMALL, opponent="flee")
    step_fn = jax.jit(env.transition)
    # a tiger on the left, a wall on the right: the deer steps up, down or stays, never into the wall
    s = craft(env, base, make_bodies, {0: (3, 5), D0: (4, 5), D1: (9, 9)}, walls=[(5, 5)])
    seen = set()
    for k in range(12):
        nxt, _ = step_fn(jax.random.PRNGKey(k), s, jnp.full(4, STAY))
        seen.add(tuple(np.asarray(nxt.world.bodies.pos)[D0]))
    assert seen <= {(4, 4), (4, 6), (4, 5)} and len(seen) > 1
    # no tiger in view (view 1): random moves, all four directions over a few keys
    s = craft(env, base, make_bodies, {0: (1, 1), D0: (5, 5), D1: (9, 9)})
    seen = {tuple(np.asarray(step_fn(jax.random.PRNGKey(k), s, jnp.full(4, STAY))[0].world.bodies.pos)[D0])
            for k in range(40)}
    assert {(5, 4), (4, 5), (6, 5), (5, 6)} <= seen


def test_counts_drawn_per_episode():
    env = make("tiger", map_size=14, n_tigers=(2, 4), n_max=5, n_deer=(1, 3), n_max_deer=4)
    states, ts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 64))
    alive = np.asarray(states.world.bodies.alive)
    tigers, deer = alive[:, :5].sum(1), alive[:, 5:].sum(1)
    assert set(tigers.tolist()) == {2, 3, 4} and set(deer.tolist()) == {1, 2, 3}
    np.testing.assert_array_equal(tigers, np.asarray(states.world.n_tigers))
    np.testing.assert_array_equal(deer, np.asarray(states.world.n_deer))
    np.testing.assert_array_equal(np.asarray(ts.active).sum(1), tigers)
    assert (np.sort(alive[:, :5], 1)[:, ::-1] == alive[:, :5]).all()  # the first slots hold the bodies
    same = make("tiger", map_size=14, n_tigers=(2, 4), n_max=5)  # n_deer=None: as many deer as tigers
    states, _ = jax.jit(jax.vmap(same.reset))(jax.random.split(jax.random.PRNGKey(4), 32))
    alive = np.asarray(states.world.bodies.alive)
    np.testing.assert_array_equal(alive[:, :5].sum(1), alive[:, 5:].sum(1))
    assert len(set(alive[:, :5].sum(1).tolist())) == 3


def test_deer_can_learn(base, make_bodies):
    env = make("tiger", **SMALL, learner_team="deer")
    assert env.learner_team == "deer" and env.obs_shape == (3, 3, 5) and env.num_actions == 5
    assert env.n_max == 3 and env.agent_range == (2, 2)
    s = craft(env, base, make_bodies, {0: (3, 5), 1: (5, 5), D0: (4, 5), D1: (9, 9)})
    # the tigers are the random opponent here; the deer's reward is -0.1 per attack taken
    _, out = step(env, jax.jit(env.transition_teams), s, {0: RIGHT, 1: LEFT})
    np.testing.assert_allclose(out.rewards[1], [-0.2, 0, 0], atol=1e-6)
    state, ts = jax.jit(env.reset)(jax.random.PRNGKey(5))
    assert ts.obs.shape == (3, 3, 3, 5) and np.asarray(ts.active).tolist() == [True, True, False]
    state, ts = jax.jit(env.step)(jax.random.PRNGKey(6), state, jnp.full(3, 2, jnp.int32))
    assert ts.reward.shape == (3,)
    with pytest.raises(ValueError, match="drives the deer"):
        make("tiger", **SMALL, learner_team="deer", opponent="flee")


@pytest.mark.parametrize("bad,match", [
    (dict(n_tigers=30), "exceeds n_max"),
    (dict(n_tigers=(0, 3)), "lo <= hi"),
    (dict(n_tigers=(5, 3)), "lo <= hi"),
    (dict(n_tigers=2.5), "int or a"),
    (dict(n_max=25, n_max_deer=10), "as many deer"),
    (dict(n_deer=(1, 30)), "exceeds n_max"),
    (dict(walls=1.0), "walls"),
    (dict(map_size=8), "too small"),
    (dict(map_size=2.0), "map_size"),
    (dict(max_steps=0), "max_steps"),
    (dict(learner_team="wolves"), "learner_team"),
    (dict(opponent="chase"), "opponent"),
    (dict(tiger_damage=0.0), "hurt deer"),
    (dict(tiger_attack=0.0), "hurt deer"),
    (dict(deer_hp=0.0), "hp must be > 0"),
    (dict(deer_recover=-0.1), "deer_recover"),
    (dict(no_such_option=1), "unknown option"),
])
def test_bad_configs_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        make("tiger", **bad)

"""Cooperative Pursuit's rules on hand-crafted layouts (small map, no random walls).

A state comes from ``env.reset`` with ``state.world.bodies`` replaced by hand-painted
bodies; the sheep are driven by fixed actions through ``env.transition_teams`` (whose
``rewards`` are the wolves', then the sheep's).
Wolves are 2x2 with attack range 2: their 8 attack cells are edge-adjacent to the body
(``attack(wolf, cell)`` picks the action), sheep are 1x1 with speed 1.5 (9 moves).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import AutoReset, EpisodeStats, PolicyOpponent, make

WORLD = "pursuit"  # conftest's env, teams and base fixtures build it with SMALL
SMALL = dict(map_size=12, n_wolves=4, n_max=4, n_sheep=1, n_max_sheep=2, walls=0.0, max_steps=50)
N_WOLF = 4
WOLF_STAY = 2


def craft(env, base, wolves, sheep):
    """``base`` (a Match) with wolves and sheep at the given top-left cells."""
    g = env.grid
    w0, s0 = g.groups
    pos = np.zeros((g.n, 2), np.int32)
    alive = np.zeros(g.n, bool)
    pos[: len(wolves)] = wolves
    alive[: len(wolves)] = True
    pos[s0.start: s0.start + len(sheep)] = sheep
    alive[s0.start: s0.start + len(sheep)] = True
    m = g.paint(jnp.asarray(g.base_map()), jnp.asarray(pos), jnp.asarray(alive))
    painted = np.asarray(m)
    assert (painted < g.n).sum() == 4 * len(wolves) + len(sheep), "overlapping hand-built layout"
    bodies = base.world.bodies.replace(map=m.astype(base.world.bodies.map.dtype), pos=jnp.asarray(pos),
                                       hp=jnp.ones(g.n, jnp.float32), alive=jnp.asarray(alive))
    world = base.world.replace(bodies=bodies, n_wolves=jnp.asarray(len(wolves), jnp.int32),
                               n_sheep=jnp.asarray(len(sheep), jnp.int32), t=jnp.zeros((), jnp.int32))
    return base.replace(world=world)


def attack(env, wolf_pos, target):
    """The wolf action that attacks cell ``target`` from a body at ``wolf_pos``."""
    body = env.grid.groups[0].body
    off = tuple(int(v) for v in np.asarray(target) - np.asarray(wolf_pos) - body.width // 2)
    k = [tuple(o) for o in body.attacks.tolist()].index(off)
    return len(body.moves) + k


def wolf_actions(chosen):
    a = np.full(N_WOLF, WOLF_STAY, np.int32)
    for s, v in chosen.items():
        a[s] = v
    return jnp.asarray(a)


def sheep_actions(env, a0):
    sheep = env.grid.groups[1]
    a = np.full(sheep.size, sheep.body.noop, np.int32)
    a[0] = a0
    return jnp.asarray(a)


def step(env, teams, state, wolves, sheep_a=None):
    sa = sheep_actions(env, env.grid.groups[1].body.noop if sheep_a is None else sheep_a)
    world, out = teams(jax.random.PRNGKey(1), state.world, wolf_actions(wolves), sa)
    return world, jax.tree.map(np.asarray, out)


def test_miss_costs_the_attack_penalty(env, teams, base):
    s = craft(env, base, [(3, 3), (7, 7)], [(9, 2)])
    world, out = step(env, teams, s, {0: attack(env, (3, 3), (2, 3))})  # empty cell left of the body
    np.testing.assert_allclose(out.rewards[0], [-0.2, 0, 0, 0], atol=1e-6)
    assert out.info["misses"] == 1 and out.info["hits"] == 0
    assert out.info["sheep_reward"] == 0
    assert out.rewards[0].dtype == np.float32 and out.rewards[1].dtype == np.float32


def test_attack_on_wall_or_wolf_is_a_miss(env, teams, base):
    s = craft(env, base, [(1, 1), (3, 1)], [(9, 9)])
    world, out = step(env, teams, s, {0: attack(env, (1, 1), (0, 1)), 1: attack(env, (3, 1), (2, 1))})
    np.testing.assert_allclose(out.rewards[0][:2], [-0.2, -0.2], atol=1e-6)
    assert out.info["misses"] == 2 and out.info["hits"] == 0


def test_hit_on_sheep_nets_08(env, teams, base):
    s = craft(env, base, [(3, 3), (7, 7)], [(5, 3)])
    world, out = step(env, teams, s, {0: attack(env, (3, 3), (5, 3))})
    np.testing.assert_allclose(out.rewards[0], [0.8, 0, 0, 0], atol=1e-6)
    assert out.info["hits"] == 1 and out.info["misses"] == 0
    assert out.info["sheep_reward"] == pytest.approx(-1.0)
    np.testing.assert_allclose(out.rewards[1], [-1.0, 0.0], atol=1e-6)  # the sheep's own reward, per slot
    # wolves do no damage: the sheep is still there at full hp
    sheep = env.grid.groups[1].start
    assert bool(world.bodies.alive[sheep]) and float(world.bodies.hp[sheep]) == 1.0
    assert not bool(out.terminated) and not bool(out.truncated)


def test_two_wolves_tag_the_same_sheep(env, teams, base):
    s = craft(env, base, [(3, 3), (6, 3)], [(5, 3)])
    a = {0: attack(env, (3, 3), (5, 3)), 1: attack(env, (6, 3), (5, 3))}
    assert a == {0: 5 + 3, 1: 5 + 2}  # the indices magent2 uses for this layout
    world, out = step(env, teams, s, a)
    np.testing.assert_allclose(out.rewards[0], [0.8, 0.8, 0, 0], atol=1e-6)
    assert out.info["hits"] == 2
    assert out.info["sheep_reward"] == pytest.approx(-2.0)  # one sheep, hit twice
    np.testing.assert_allclose(out.rewards[1], [-2.0, 0.0], atol=1e-6)


def test_inactive_wolf_gets_no_reward(env, teams, base):
    s = craft(env, base, [(3, 3)], [(5, 3)])  # wolves 1-3 inactive; they "attack" anyway
    world, out = step(env, teams, s, {0: attack(env, (3, 3), (5, 3)), 1: 6, 2: 7, 3: 12})
    np.testing.assert_allclose(out.rewards[0], [0.8, 0, 0, 0], atol=1e-6)
    assert out.info["misses"] == 0


def test_surrounded_sheep_cannot_move(env, teams, base):
    # four 2x2 wolves in a pinwheel cover all 8 neighbours of the sheep at (5, 5)
    wolves = [(4, 3), (6, 4), (5, 6), (3, 5)]
    s = craft(env, base, wolves, [(5, 5)])
    sheep = env.grid.groups[1]
    assert sheep.body.num_actions == 9
    for a in range(sheep.body.num_actions):
        world, _ = step(env, teams, s, {}, a)
        assert tuple(np.asarray(world.bodies.pos)[sheep.start]) == (5, 5), a
        np.testing.assert_array_equal(np.asarray(world.bodies.pos)[:4], wolves)
    # control: without the right-hand wolf the sheep escapes to the right
    s = craft(env, base, [(4, 3), (5, 6), (3, 5)], [(5, 5)])
    right = [tuple(m) for m in sheep.body.moves.tolist()].index((1, 0))
    world, _ = step(env, teams, s, {}, right)
    assert tuple(np.asarray(world.bodies.pos)[sheep.start]) == (6, 5)


def test_wolves_are_slower_than_sheep(env, teams, base):
    wolf, sheep = (g.body for g in env.grid.groups)
    assert len(sheep.moves) == 9 and sheep.num_actions == 9
    assert len(wolf.moves) == 5 and len(wolf.attacks) == 8 and env.num_actions == 13
    assert max(np.abs(wolf.moves).sum(1)) == 1  # no diagonal steps
    assert env.observe_team(base.world, 1).action_mask.shape == (2, 9)
    assert env.obs_shape == (10, 10, 5)
    # the sheep steps diagonally, the wolf cannot reach the diagonal cell in one step
    s = craft(env, base, [(2, 2)], [(6, 6)])
    diag = [tuple(m) for m in sheep.moves.tolist()].index((1, 1))
    world, _ = step(env, teams, s, {}, diag)
    assert tuple(np.asarray(world.bodies.pos)[env.grid.groups[1].start]) == (7, 7)
    reach = set()
    for a in range(len(wolf.moves)):
        world, _ = step(env, teams, s, {0: a})
        reach.add(tuple(np.asarray(world.bodies.pos)[0]))
    assert reach == {(2, 1), (1, 2), (2, 2), (3, 2), (2, 3)}


def test_action_mask(env, base):
    s = craft(env, base, [(3, 3), (7, 7)], [(5, 3)])
    view = env.observe(s)
    mask = np.asarray(view.action_mask)
    assert mask[:2].all()
    assert (mask[2:].sum(1) == 1).all() and mask[2:, WOLF_STAY].all()
    assert env.grid.groups[0].body.noop == WOLF_STAY
    assert np.asarray(view.active).tolist() == [True, True, False, False]
    assert (np.asarray(view.obs)[2:] == 0).all() and (np.asarray(view.obs)[:2] > 0).any()


# ----------------------------------------------------------------------------- opponents
@pytest.mark.parametrize("wolf_at,expect", [((3, 5), (7, 7)), ((8, 5), (5, 7))])
def test_flee_moves_away_from_wolves_in_view(base, wolf_at, expect):
    env = make("pursuit", **SMALL, opponent="flee")
    s = craft(env, base, [wolf_at], [(6, 6)])
    step_fn = jax.jit(env.transition)
    eye = np.asarray(wolf_at) + 1
    sheep = env.grid.groups[1].start
    for k in range(4):
        nxt, _ = step_fn(jax.random.PRNGKey(k), s, wolf_actions({}))
        p = np.asarray(nxt.world.bodies.pos)[sheep]
        assert tuple(p) == expect, k
        assert np.hypot(*(p - eye)) > np.hypot(*(np.array([6, 6]) - eye))


def test_policy_opponent_params_survive_autoreset():
    sheep_stay, sheep_down = 4, 7  # speed-1.5 moves: index 4 is (0, 0), index 7 is (0, 1)

    def apply_fn(params, obs, mask, key):
        return jnp.full(obs.shape[0], params["move"], jnp.int32)

    cfg = {**SMALL, "n_sheep": 2, "max_steps": 3}
    env = AutoReset(make("pursuit", **cfg, opponent=PolicyOpponent(apply_fn, {"move": jnp.int32(sheep_stay)})))
    step_fn = jax.jit(env.step)
    state, ts = env.reset(jax.random.PRNGKey(3))
    assert int(env.opponent_params(state)["move"]) == sheep_stay
    state = env.with_opponent_params(state, {"move": jnp.int32(sheep_down)})
    sl = slice(env.grid.groups[1].start, env.grid.groups[1].stop)
    dones, moved_down = [], []
    for k in range(7):
        before = np.asarray(state.world.bodies.pos)[sl]
        state, ts = step_fn(jax.random.PRNGKey(100 + k), state, jnp.full(N_WOLF, WOLF_STAY, jnp.int32))
        dones.append(bool(ts.done))
        assert int(env.opponent_params(state)["move"]) == sheep_down, k
        if k == 3:  # first step of the second episode: the new params still drive the sheep
            d = np.asarray(state.world.bodies.pos)[sl] - before
            moved_down = [tuple(v) for v in d]
    assert dones == [False, False, True, False, False, True, False]
    assert set(moved_down) <= {(0, 0), (0, 1)} and (0, 1) in moved_down


def test_policy_opponent_params_through_episode_stats():
    def apply_fn(params, obs, mask, key):
        return jnp.full(obs.shape[0], params["move"], jnp.int32)

    env = EpisodeStats(AutoReset(make("pursuit", **SMALL, opponent=PolicyOpponent(apply_fn, {"move": jnp.int32(4)}))))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state, _ = jax.jit(jax.vmap(env.reset))(keys)
    state = jax.vmap(lambda s: env.with_opponent_params(s, {"move": jnp.int32(7)}))(state)
    np.testing.assert_array_equal(env.opponent_params(state)["move"], [7, 7, 7])
    state = env.with_opponent_params(state, {"move": jnp.asarray([1, 2, 3], jnp.int32)})  # batch axis given
    state, _ = jax.jit(jax.vmap(env.step))(keys, state, jnp.full((3, N_WOLF), WOLF_STAY, jnp.int32))
    np.testing.assert_array_equal(env.opponent_params(state)["move"], [1, 2, 3])
    with pytest.raises(ValueError, match="structure"):
        env.with_opponent_params(state, {"speed": jnp.int32(7)})
    with pytest.raises(ValueError, match="structure"):
        make("pursuit", **SMALL).with_opponent_params(make("pursuit", **SMALL).reset(keys[0])[0], {"move": 1})


# ----------------------------------------------------------------------------- metadata
def test_metadata(env, base):
    assert env.max_steps == 50 and env.agent_range == (4, 4) and env.learner_team == "wolves"
    assert env.obs_channels == ("wall", "own_presence", "own_hp", "other_presence", "other_hp")
    assert env.channel("other_presence") == 3 and len(env.obs_channels) == env.obs_shape[-1]
    with pytest.raises(ValueError, match="no observation channel 'sheep'"):
        env.channel("sheep")
    assert make("pursuit", n_wolves=(8, 20)).agent_range == (8, 20)
    # pos_extent: positions times pos_extent are the eye cells
    s = craft(env, base, [(3, 3), (7, 2)], [(5, 9)])
    ts = env.observe(s)
    assert env.pos_extent == SMALL["map_size"] - 1
    np.testing.assert_allclose(np.asarray(ts.pos)[:2] * env.pos_extent, [(4, 4), (8, 3)], atol=1e-5)
    with pytest.raises(NotImplementedError):
        env.optimal_return(s)


# ----------------------------------------------------------------------------- the sheep learn
SHEEP = {**SMALL, "n_wolves": (1, 4), "n_sheep": (1, 2), "learner_team": "sheep"}


def wolves_play(actions):
    """A wolf opponent that plays the fixed actions in its parameters."""
    return PolicyOpponent(lambda params, obs, mask, key: params, jnp.asarray(actions, jnp.int32))


def test_sheep_learner_spaces():
    env = make("pursuit", **SHEEP)
    sheep = env.grid.groups[1].body
    assert env.learner_team == "sheep" and env.n_max == SMALL["n_max_sheep"]
    assert env.num_actions == sheep.num_actions == 9 and env.obs_shape == (9, 9, 5)
    assert env.agent_range == (1, 2) and env.obs_channels == make("pursuit", **SMALL).obs_channels
    assert make("pursuit", **{**SHEEP, "n_sheep": None, "n_wolves": 2}).agent_range == (2, 2)  # as many as wolves
    with pytest.raises(ValueError, match="learner_team"):
        make("pursuit", **SMALL, learner_team="foxes")
    with pytest.raises(ValueError, match="'flee' drives the sheep"):
        make("pursuit", **SHEEP, opponent="flee")


def test_sheep_learner_step_by_hand(env):
    """Wolves (the opponent) attack the learning sheep: the sheep get sheep_penalty per hit taken."""
    wolves = [attack(env, (3, 3), (5, 3)), WOLF_STAY, WOLF_STAY, WOLF_STAY]
    sheep_env = make("pursuit", **SHEEP, opponent=wolves_play(wolves))
    s = craft(sheep_env, sheep_env.reset(jax.random.PRNGKey(0))[0], [(3, 3)], [(5, 3), (9, 9)])
    view = sheep_env.observe(s)
    np.testing.assert_array_equal(view.active, [True, True])
    np.testing.assert_array_equal(view.obs, env.observe_team(s.world, 1).obs)  # the sheep's own views
    wolf = np.asarray(view.obs)[0, ..., sheep_env.channel("other_presence")]
    assert wolf.sum() == 4 * 255  # the 2x2 wolf next to sheep 0, in its "other team" channel
    stay = sheep_env.grid.groups[1].body.noop
    nxt, ts = jax.jit(sheep_env.step)(jax.random.PRNGKey(0), s, jnp.full(2, stay, jnp.int32))
    np.testing.assert_allclose(ts.reward, [-1.0, 0.0], atol=1e-6)
    assert int(ts.info["hits"]) == 1 and float(ts.info["sheep_reward"]) == pytest.approx(-0.5)
    assert ts.obs.shape == (2, 9, 9, 5) and ts.action_mask.shape == (2, 9)


def test_sheep_learner_episodes():
    """Random sheep against random wolves, vmapped with auto-reset: shapes, masks and rewards."""
    env = EpisodeStats(AutoReset(make("pursuit", **{**SHEEP, "max_steps": 6})))
    batch, noop = 16, env.grid.groups[1].body.noop
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    state, ts = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    counts = np.asarray(ts.active).sum(1)
    assert counts.min() >= 1 and counts.max() <= 2 and len(set(counts.tolist())) == 2
    np.testing.assert_array_equal(counts, np.asarray(state.inner.world.n_sheep))
    ends = 0
    for k in range(13):
        assert ts.obs.shape == (batch, 2, 9, 9, 5) and ts.action_mask.shape == (batch, 2, 9)
        act, mask = np.asarray(ts.active), np.asarray(ts.action_mask)
        assert mask[act].all() and (mask[~act].sum(-1) == 1).all() and mask[~act][:, noop].all()
        assert (np.asarray(ts.obs)[~act] == 0).all()
        a = jax.vmap(lambda kk, m: jax.random.categorical(kk, jnp.where(m, 0.0, -1e9)))(
            jax.random.split(jax.random.PRNGKey(100 + k), batch), ts.action_mask).astype(jnp.int32)
        state, nts = step(jax.random.split(jax.random.PRNGKey(200 + k), batch), state, a)
        r = np.asarray(nts.reward)
        assert (r[~act] == 0).all() and (r <= 0).all() and np.allclose(r, np.round(r))  # -1 per hit taken
        n_sheep = np.maximum(counts, 1)
        np.testing.assert_allclose(r.sum(1) / n_sheep, np.asarray(nts.info["sheep_reward"]), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(nts.truncated), (k + 1) % 6 == 0)
        ends += int(np.asarray(nts.done).sum())
        ts, counts = nts, np.asarray(state.inner.world.n_sheep)
    assert ends == 2 * batch


# ----------------------------------------------------------------------------- global state
def test_global_state_is_the_minimap_and_the_counts(env, teams, base):
    side = 10
    assert env.cfg.minimap == side and env.state_shape == (3 * side * side + 2,)
    assert make("pursuit").state_shape == (302,)
    ts = env.observe(base)  # a reset state: 4 of 4 wolves, 1 of 2 sheep slots
    assert ts.state.shape == env.state_shape and ts.state.dtype == jnp.float32
    mm = np.asarray(env.grid.minimap(base.world.bodies, side)).reshape(-1)
    np.testing.assert_array_equal(ts.state, np.concatenate([mm, [1.0, 0.5]]).astype(np.float32))
    # by hand: 12 rows into 10 blocks (row y in block y * 10 // 12), so rows 3-4 and 5, 9 are blocks of one row
    s = craft(env, base, [(3, 3)], [(5, 3), (9, 9)])
    state = np.asarray(env.observe(s).state)
    grid = state[:-2].reshape(side, side, 3)
    wolves, sheep = np.zeros((side, side)), np.zeros((side, side))
    wolves[2:4, 2:4] = 1.0  # the 2x2 wolf's cells x, y in 3-4: blocks 2-3
    sheep[2, 4] = sheep[7, 7] = 1.0
    np.testing.assert_array_equal(grid[..., 1], wolves)
    np.testing.assert_array_equal(grid[..., 2], sheep)
    assert grid[0, 0, 0] == 0.75 and grid[0, 1, 0] == 0.5 and grid[1, 1, 0] == 0.0  # rows/cols 0-1 are block 0
    np.testing.assert_array_equal(state[-2:], [0.25, 1.0])
    # the state follows the step, and is the same whichever team learns
    world, _ = step(env, teams, s, {0: 4})  # the wolf steps down: rows 4-5, blocks 3-4
    moved = np.asarray(env.observe_team(world, 0).state)[:-2].reshape(side, side, 3)[..., 1]
    wolves[2, 2:4], wolves[4, 2:4] = 0.0, 1.0
    np.testing.assert_array_equal(moved, wolves)
    sheep_env = make("pursuit", **SMALL, learner_team="sheep")
    assert sheep_env.state_shape == env.state_shape
    np.testing.assert_array_equal(sheep_env.observe(s).state, state)
    np.testing.assert_array_equal(sheep_env.observe_team(world, 1).state, env.observe_team(world, 0).state)


def test_minimap_zero_has_no_global_state():
    env = make("pursuit", **SMALL, minimap=0)
    assert env.state_shape is None
    _, ts = env.reset(jax.random.PRNGKey(0))
    assert ts.state is None
    assert make("pursuit", **SMALL, minimap=12).state_shape == (3 * 144 + 2,)  # the map cell by cell


@pytest.mark.parametrize("bad", [-1, 2.5, "10", 13])
def test_minimap_option_is_checked(bad):
    with pytest.raises(ValueError, match="minimap"):
        make("pursuit", **SMALL, minimap=bad)

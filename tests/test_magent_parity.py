"""Parity with the magent2 package (0.3.4) on identical hand-built scenarios.

magent2's raw ``GridWorld`` is driven as in ``shared/reference/magent_examples/semantics.py``:
register agent types, add groups, place agents with ``add_agents(method="custom")``
(positions are the (x, y) top-left cell of the body, as ours), ``set_action``/``step``.
Only rules where the two engines are meant to coincide are compared (the documented
deviations, simultaneous moves and attacks, are avoided by the layouts).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

magent2 = pytest.importorskip("magent2")
gw = pytest.importorskip("magent2.gridworld")

from envs_jax import make  # noqa: E402
from envs_jax.grid import BodyType, Grid, Group  # noqa: E402


def magent(types, groups, size=12, rules=None):
    cfg = gw.Config()
    cfg.set({"map_width": size, "map_height": size})
    for name, attrs in types.items():
        cfg.register_agent_type(name, dict(attrs))
    handles = [cfg.add_group(t) for t in groups]
    if rules:
        rules(cfg, handles)
    env = gw.GridWorld(cfg)
    return env, env.get_handles()


def mstep(env, handles, acts):
    for h, a in zip(handles, acts, strict=True):
        env.set_action(h, np.asarray(a, np.int32))
    done = env.step()
    out = [(env.get_pos(h).tolist(), env.get_reward(h).tolist(), env.get_alive(h).tolist()) for h in handles]
    env.clear_dead()
    return done, out


def mtype(width=1, hp=1, speed=1, view=2, attack=1, **kw):
    return {"width": width, "length": width, "hp": hp, "speed": speed, "view_range": gw.CircleRange(view),
            "attack_range": gw.CircleRange(attack), **kw}


# ----------------------------------------------------------------------------- action layout
@pytest.mark.parametrize("speed", [1, 1.5, 2, 3])
def test_move_deltas(speed):
    env, (h,) = magent({"a": mtype(speed=speed)}, ["a"], size=20)
    n_move, _ = env.get_view2attack(h)
    deltas = []
    for k in range(n_move):
        env.reset()
        env.add_agents(h, method="custom", pos=[(10, 10)])
        env.set_action(h, np.array([k], np.int32))
        env.step()
        p = env.get_pos(h)[0]
        deltas.append((int(p[0]) - 10, int(p[1]) - 10))
    ours = BodyType("a", speed=speed, attack_range=1)
    assert [tuple(d) for d in ours.moves.tolist()] == deltas
    assert ours.num_actions == int(env.get_action_space(h)[0])
    assert tuple(ours.moves[ours.noop]) == (0, 0)


@pytest.mark.parametrize("width", [1, 2])
@pytest.mark.parametrize("radius", [1, 1.5, 2, 3])
def test_attack_cells(width, radius):
    view = 5
    env, (h,) = magent({"a": mtype(width=width, view=view, attack=radius)}, ["a"], size=20)
    base, v2a = env.get_view2attack(h)
    v2a = np.asarray(v2a)
    c = math.floor(view)
    n_att = int(env.get_action_space(h)[0]) - int(base)
    cells = {}
    for i, j in zip(*np.nonzero(v2a >= 0), strict=True):
        cells[int(v2a[i, j])] = (int(j) - c, int(i) - c)  # view cell -> offset from the eye
    theirs = [cells[k] for k in range(n_att)]
    ours = BodyType("a", width=width, view_range=view, attack_range=radius)
    assert [tuple(o) for o in ours.attacks.tolist()] == theirs
    assert len(ours.moves) == int(base)


@pytest.mark.parametrize("width", [1, 2])
@pytest.mark.parametrize("radius", [1, 2, 4, 5, 6, 7])
def test_view_side(width, radius):
    env, (h,) = magent({"a": mtype(width=width, view=radius)}, ["a"], size=20)
    vh, vw, _ = (int(v) for v in env.get_view_space(h))
    side = BodyType("a", width=width, view_range=radius).view_side
    assert side == vh == vw


@pytest.mark.parametrize("width,radius", [(1, 4), (2, 5), (1, 2.5)])
def test_view_circle(width, radius, make_bodies):
    """Walls everywhere around one agent: the wall channel is the view circle in both engines."""
    size, at = 30, (14, 14)
    walls = [(x, y) for x in range(3, 27) for y in range(3, 27)
             if not (at[0] <= x < at[0] + width and at[1] <= y < at[1] + width)]
    env, (h,) = magent({"a": mtype(width=width, view=radius)}, ["a"], size=size)
    env.reset()
    env.add_walls(method="custom", pos=walls)
    env.add_agents(h, method="custom", pos=[at])
    theirs = np.asarray(env.get_observation(h)[0])[0]
    body = BodyType("a", width=width, view_range=radius, attack_range=1)
    grid = Grid(size, size, (Group(body, 0, 1),))
    ours = np.asarray(grid.view(make_bodies(grid, {0: at}, walls=walls), 0))[0]
    assert ours.shape == theirs.shape
    np.testing.assert_array_equal(ours, np.round(255 * theirs).astype(np.uint8))
    wall = ours[..., grid.channel_names().index("wall")]
    assert wall.sum() > 0 and (wall == 0).any()


# ----------------------------------------------------------------------------- moves both engines agree on
@pytest.mark.parametrize("layout,acts", [
    ([(3, 3), (5, 3)], [3, 1]),  # both into (4, 3): slot 0 wins
    ([(5, 3), (3, 3)], [1, 3]),  # same from the other side: slot 0 still wins
    ([(3, 3), (4, 3)], [3, 1]),  # swap: both fail
    ([(4, 3), (5, 3)], [3, 2]),  # blocked by a standing agent
    ([(1, 1), (5, 5)], [1, 0]),  # into the border wall
])
def test_move_resolution(layout, acts, jit_step, make_bodies):
    env, (h,) = magent({"a": mtype()}, ["a"])
    env.reset()
    env.add_agents(h, method="custom", pos=layout)
    _, out = mstep(env, [h], [acts])
    theirs = [tuple(p) for p in out[0][0]]
    body = BodyType("a", view_range=2, attack_range=1)
    grid = Grid(12, 12, (Group(body, 0, 2),))
    nb, _ = jit_step(grid)(make_bodies(grid, dict(enumerate(layout))), jnp.asarray(acts, jnp.int32))
    assert [tuple(p) for p in np.asarray(nb.pos).tolist()] == theirs


# ----------------------------------------------------------------------------- hp and death
ATT = dict(damage=1)
VIC = dict(hp=2, attack=0)


def test_damage_and_death(jit_step, make_bodies):
    """hp 2, damage 1: the victim dies on the 3rd hit in both engines."""
    env, hs = magent({"att": mtype(**ATT), "vic": mtype(**VIC)}, ["att", "vic"])
    env.reset()
    env.add_agents(hs[0], method="custom", pos=[(3, 3)])
    env.add_agents(hs[1], method="custom", pos=[(4, 3)])
    base, _ = env.get_view2attack(hs[0])
    theirs = []
    for _ in range(3):
        _, out = mstep(env, hs, [[base + 2], [2]])  # attack +x
        theirs.append(bool(out[1][2][0]) if out[1][2] else False)
    grid = Grid(12, 12, (Group(BodyType("att", view_range=2, attack_range=1, damage=1), 0, 1),
                         Group(BodyType("vic", hp=2, view_range=2), 1, 1)))
    b = make_bodies(grid, {0: (3, 3), 1: (4, 3)})
    ours = []
    for _ in range(3):
        b, _ = jit_step(grid)(b, jnp.asarray([5 + 2, 2], jnp.int32))
        ours.append(bool(b.alive[1]))
    assert theirs == ours == [True, True, False]


OWN_HP = Grid(12, 12, (Group(BodyType("a"), 0, 1), Group(BodyType("b"), 1, 1))).channel_names().index("own_hp")


def _own_hp(env, handle, view):
    """The own-hp channel at the eye of each of magent2's views (its channels are laid out as ours)."""
    v = np.asarray(env.get_observation(handle)[0])
    c = math.floor(view)
    return v[:, c, c, OWN_HP]


def test_hp_observed_after_hits(jit_step, make_bodies):
    """The victim's own hp channel after one hit: 0.5 in magent2, round(255 * 0.5) in ours."""
    env, hs = magent({"att": mtype(**ATT), "vic": mtype(**VIC)}, ["att", "vic"])
    env.reset()
    env.add_agents(hs[0], method="custom", pos=[(3, 3)])
    env.add_agents(hs[1], method="custom", pos=[(4, 3)])
    mstep(env, hs, [[5 + 2], [2]])
    theirs = _own_hp(env, hs[1], 2)
    grid = Grid(12, 12, (Group(BodyType("att", view_range=2, attack_range=1, damage=1), 0, 1),
                         Group(BodyType("vic", hp=2, view_range=2), 1, 1)))
    b, _ = jit_step(grid)(make_bodies(grid, {0: (3, 3), 1: (4, 3)}), jnp.asarray([7, 2], jnp.int32))
    ours = np.asarray(grid.view(b, 1))[:, 2, 2, grid.channel_names().index("own_hp")]
    assert theirs.tolist() == [0.5]
    assert ours.tolist() == np.round(255 * theirs).astype(int).tolist()


def test_starvation_step(jit_step, make_bodies):
    """hp 2, step_recover -0.1 (float32 arithmetic in both): same step of death."""
    env, (h,) = magent({"t": mtype(hp=2, step_recover=-0.1)}, ["t"])
    env.reset()
    env.add_agents(h, method="custom", pos=[(5, 5)])
    theirs = None
    for k in range(1, 40):
        _, out = mstep(env, [h], [[2]])
        if not out[0][2] or not out[0][2][0]:
            theirs = k
            break
    grid = Grid(12, 12, (Group(BodyType("t", hp=2, view_range=2, attack_range=1, step_recover=-0.1), 0, 1),))
    b = make_bodies(grid, {0: (5, 5)})
    ours = None
    for k in range(1, 40):
        b, _ = jit_step(grid)(b, jnp.asarray([2], jnp.int32))
        if not bool(b.alive[0]):
            ours = k
            break
    assert theirs is not None and ours == theirs


KILL_TIGER = dict(hp=10, view=2, attack=1, damage=1, step_recover=-0.5)
KILL_DEER = dict(hp=0.5, attack=0, view=1, kill_supply=3)


@pytest.mark.parametrize("start_hp_steps", [0, 4])
def test_kill_supply_then_recover(start_hp_steps, jit_step, make_bodies):
    env, hs = magent({"deer": mtype(**KILL_DEER), "tiger": mtype(**KILL_TIGER)}, ["deer", "tiger"])
    env.reset()
    env.add_agents(hs[0], method="custom", pos=[(5, 5)])
    env.add_agents(hs[1], method="custom", pos=[(4, 5)])
    for _ in range(start_hp_steps):
        mstep(env, hs, [[2], [2]])
    _, out = mstep(env, hs, [[2], [5 + 2]])
    assert out[0][2] == [False]
    theirs = float(_own_hp(env, hs[1], 2)[0]) * 10
    grid = Grid(12, 12, (Group(BodyType("deer", hp=0.5, kill_supply=3), 0, 1),
                         Group(BodyType("tiger", hp=10, view_range=2, attack_range=1, damage=1,
                                        step_recover=-0.5), 1, 1)))
    b = make_bodies(grid, {0: (5, 5), 1: (4, 5)})
    step = jit_step(grid)
    for _ in range(start_hp_steps):
        b, _ = step(b, jnp.asarray([2, 2], jnp.int32))
    b, _ = step(b, jnp.asarray([2, 7], jnp.int32))
    assert not bool(b.alive[0])
    assert float(b.hp[1]) == pytest.approx(theirs, abs=1e-5)


# ----------------------------------------------------------------------------- pursuit
PRED = dict(width=2, hp=1, speed=1, view=5, attack=2, attack_penalty=-0.2)
PREY = dict(hp=1, speed=1.5, view=4, attack=0)


def pursuit_rules(cfg, hs):
    a = gw.AgentSymbol(hs[0], index="any")
    b = gw.AgentSymbol(hs[1], index="any")
    cfg.add_reward_rule(gw.Event(a, "attack", b), receiver=[a, b], value=[1, -1])


def magent_pursuit(wolves, sheep, walls=()):
    env, hs = magent({"predator": mtype(**PRED), "prey": mtype(**PREY)}, ["predator", "prey"],
                     rules=pursuit_rules)
    env.reset()
    if walls:
        env.add_walls(method="custom", pos=list(walls))
    env.add_agents(hs[0], method="custom", pos=list(wolves))
    env.add_agents(hs[1], method="custom", pos=list(sheep))
    return env, hs


@pytest.fixture(scope="module")
def pursuit():
    env = make("pursuit", map_size=12, n_wolves=2, n_max=2, n_sheep=2, n_max_sheep=2, walls=0.0)
    return env, jax.jit(env.transition_teams), env.reset(jax.random.PRNGKey(0))[0]


def our_world(env, base, wolves, sheep, walls=()):
    g = env.grid
    pos = np.zeros((g.n, 2), np.int32)
    alive = np.zeros(g.n, bool)
    pos[: len(wolves)] = wolves
    alive[: len(wolves)] = True
    s0 = g.groups[1].start
    pos[s0: s0 + len(sheep)] = sheep
    alive[s0: s0 + len(sheep)] = True
    m = jnp.asarray(g.base_map())
    if walls:
        m = g.add_walls(m, jnp.asarray(walls, jnp.int32))
    m = g.paint(m, jnp.asarray(pos), jnp.asarray(alive))
    bodies = base.world.bodies.replace(map=m, pos=jnp.asarray(pos), hp=jnp.ones(g.n, jnp.float32),
                                       alive=jnp.asarray(alive))
    return base.world.replace(bodies=bodies, n_wolves=jnp.asarray(len(wolves), jnp.int32),
                              n_sheep=jnp.asarray(len(sheep), jnp.int32))


@pytest.mark.parametrize("wolves,sheep,wolf_acts", [
    ([(3, 3), (6, 3)], [(5, 3)], [5 + 3, 5 + 2]),  # two wolves tag the same sheep: +0.8 each, sheep -2
    ([(3, 3), (6, 3)], [(5, 3)], [5 + 0, 2]),  # tag an empty cell: -0.2
    ([(3, 3), (7, 7)], [(5, 4), (9, 9)], [5 + 5, 5 + 7]),  # one hit, one miss
    ([(3, 3), (5, 3)], [(9, 9)], [5 + 5, 5 + 0]),  # a wolf attacks a wolf: a miss
])
def test_pursuit_rewards(pursuit, wolves, sheep, wolf_acts):
    env, teams, base = pursuit
    menv, hs = magent_pursuit(wolves, sheep)
    noop_sheep = env.grid.groups[1].body.noop
    _, out = mstep(menv, hs, [wolf_acts, [noop_sheep] * len(sheep)])
    pred_rew, prey_rew = np.asarray(out[0][1]), np.asarray(out[1][1])
    world = our_world(env, base, wolves, sheep)
    sheep_acts = jnp.full(env.grid.groups[1].size, noop_sheep, jnp.int32)
    _, step = teams(jax.random.PRNGKey(0), world, jnp.asarray(wolf_acts, jnp.int32), sheep_acts)
    wolf_rew, sheep_rew = (np.asarray(r) for r in step.rewards)
    np.testing.assert_allclose(wolf_rew[: len(wolves)], pred_rew, atol=1e-6)
    np.testing.assert_allclose(sheep_rew[: len(sheep)], prey_rew, atol=1e-6)  # what learning sheep receive
    assert float(step.info["sheep_reward"]) * len(sheep) == pytest.approx(prey_rew.sum(), abs=1e-6)
    assert int(step.info["hits"]) == int(round(-prey_rew.sum()))


LAYOUTS = [
    # (wolves, sheep, walls): the second wolf sits in a corner so its view runs past the map
    ([(4, 4), (1, 1)], [(4, 7), (8, 4)], [(2, 4), (7, 9)]),
    ([(6, 6), (9, 1)], [(4, 9), (10, 10)], [(5, 3)]),
]


@pytest.mark.parametrize("wolves,sheep,walls", LAYOUTS)
@pytest.mark.parametrize("team", [0, 1])
def test_observation_layout(pursuit, wolves, sheep, walls, team):
    """Our view == round(255 * magent2's view) on every cell inside the map.

    Convention difference: cells *beyond* the map (outside its outer wall ring) read as
    wall in ours (documented in ``envs_jax.grid``) and as all-zero in magent2, so those
    cells are compared separately.
    """
    env, _, base = pursuit
    menv, hs = magent_pursuit(wolves, sheep, walls)
    theirs = np.asarray(menv.get_observation(hs[team])[0])
    ours = np.asarray(env.observe_team(our_world(env, base, wolves, sheep, walls), team).obs)[: len(theirs)]
    assert ours.shape == theirs.shape
    body = env.grid.groups[team].body
    c = math.floor(body.view_range)
    side = ours.shape[1]
    pos = wolves if team == 0 else sheep
    for k, p in enumerate(pos):
        eye = np.asarray(p) + body.width // 2
        ii, jj = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        x, y = eye[0] + jj - c, eye[1] + ii - c
        inside = (x >= 0) & (x < 12) & (y >= 0) & (y < 12)
        np.testing.assert_array_equal(ours[k][inside], np.round(255 * theirs[k][inside]).astype(np.uint8))
        # beyond the map: zero in magent2, wall (in the view circle) in ours
        assert (theirs[k][~inside] == 0).all()
        wall = env.channel("wall")
        assert (np.delete(ours[k][~inside], wall, axis=-1) == 0).all()
        if team == 0 and k == 1 and wolves[1] == (1, 1):
            assert (~inside).any() and (ours[k][~inside][:, wall] == 255).any()
    assert (theirs[..., env.channel("other_presence")] > 0).any()  # the other team is in view (a meaningful test)

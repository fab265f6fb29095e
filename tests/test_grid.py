"""The grid engine's rules (``envs_jax.grid``) on small hand-built scenarios.

Every scenario builds a ``Grid``, paints bodies on ``base_map()`` (+ ``add_walls``),
calls ``Grid.step`` once or a few times and checks positions, the id map, hp and the
``Outcome`` flags against outcomes worked out by hand from the module docstring.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax.grid import SPAWN_ROUNDS, Bodies, BodyType, Grid, Group, circle_offsets

# --- bodies and grids shared by the tests (one compilation of ``step`` per grid) -------------
# 1x1, speed 1 -> moves: 0 up (0,-1), 1 left, 2 stay, 3 right, 4 down;
# attack range 1 -> attacks 5 up, 6 left, 7 right, 8 down (offsets from the eye).
UP, LEFT, STAY, RIGHT, DOWN = 0, 1, 2, 3, 4
A_UP, A_LEFT, A_RIGHT, A_DOWN = 5, 6, 7, 8

FIGHTER = BodyType("fighter", hp=2, speed=1, view_range=3, attack_range=1, damage=1)
TARGET = BodyType("target", hp=2, speed=1, view_range=2, attack_range=1, damage=1)
DUEL = Grid(12, 12, (Group(FIGHTER, 0, 3), Group(TARGET, 3, 3)))  # slots 0-2 fighters, 3-5 targets

DEER = BodyType("deer", hp=2, kill_supply=3, step_recover=0.5)
TIGER = BodyType("tiger", hp=10, view_range=1, attack_range=1, damage=1, step_recover=-0.5)
HUNT = Grid(12, 12, (Group(DEER, 0, 2), Group(TIGER, 2, 2)))  # slots 0-1 deer, 2-3 tigers

WOLF = BodyType("wolf", width=2, hp=1, speed=1, view_range=5, attack_range=2)
PECKER = BodyType("pecker", hp=1, speed=1, view_range=1, attack_range=1, damage=1)
BIG = Grid(16, 16, (Group(WOLF, 0, 3), Group(PECKER, 3, 2)))  # slots 0-2 wolves, 3-4 peckers
WALL, OWN, OWN_HP, OTHER, OTHER_HP = (DUEL.channel_names().index(c) for c in
                                      ("wall", "own_presence", "own_hp", "other_presence", "other_hp"))


def run(jit_step, grid, bodies, acts):
    nb, out = jit_step(grid)(bodies, acts)
    return nb, jax.tree.map(np.asarray, out)


def xy(bodies, slot):
    return tuple(int(v) for v in np.asarray(bodies.pos)[slot])


# ------------------------------------------------------------------------------- moves
def test_move_into_free_cell(jit_step, make_bodies, actions, cell):
    b = make_bodies(DUEL, {0: (3, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT}))
    assert xy(nb, 0) == (4, 3)
    assert out.moved[0] and not out.blocked[0]
    assert cell(DUEL, nb, 4, 3) == 0
    assert cell(DUEL, nb, 3, 3) == DUEL.empty


def test_move_deltas_by_action_index(jit_step, make_bodies, actions):
    expect = {UP: (5, 4), LEFT: (4, 5), STAY: (5, 5), RIGHT: (6, 5), DOWN: (5, 6)}
    for a, dest in expect.items():
        nb, out = run(jit_step, DUEL, make_bodies(DUEL, {0: (5, 5)}), actions(DUEL, {0: a}))
        assert xy(nb, 0) == dest, a
        assert not out.blocked[0]
        assert bool(out.moved[0]) == (a != STAY)  # "stay" is not a move: neither moved nor blocked


def test_move_into_border_wall_is_blocked(jit_step, make_bodies, actions, cell):
    b = make_bodies(DUEL, {0: (1, 1)})
    for a in (UP, LEFT):
        nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: a}))
        assert xy(nb, 0) == (1, 1)
        assert out.blocked[0] and not out.moved[0]
        assert cell(DUEL, nb, 1, 1) == 0


def test_move_into_interior_wall_is_blocked(jit_step, make_bodies, actions, cell):
    b = make_bodies(DUEL, {0: (3, 3)}, walls=[(4, 3)])
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT}))
    assert xy(nb, 0) == (3, 3) and out.blocked[0]
    assert cell(DUEL, nb, 4, 3) == DUEL.wall


def test_move_into_standing_body_is_blocked(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (3, 3), 4: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT}))
    assert xy(nb, 0) == (3, 3) and xy(nb, 4) == (4, 3)
    assert out.blocked[0] and not out.blocked[4]


@pytest.mark.parametrize("low_from_left", [True, False])
def test_contested_cell_goes_to_lowest_slot(jit_step, make_bodies, actions, cell, low_from_left):
    # slots 1 and 4 both jump into (4, 3); slot 1 wins whichever side it comes from
    lo, hi = ((3, 3), (5, 3)) if low_from_left else ((5, 3), (3, 3))
    a_lo, a_hi = (RIGHT, LEFT) if low_from_left else (LEFT, RIGHT)
    b = make_bodies(DUEL, {1: lo, 4: hi})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {1: a_lo, 4: a_hi}))
    assert xy(nb, 1) == (4, 3) and xy(nb, 4) == hi
    assert out.moved[1] and not out.blocked[1]
    assert out.blocked[4] and not out.moved[4]
    assert cell(DUEL, nb, 4, 3) == 1 and cell(DUEL, nb, *hi) == 4 and cell(DUEL, nb, *lo) == DUEL.empty


def test_swap_fails(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (3, 3), 1: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT, 1: LEFT}))
    assert xy(nb, 0) == (3, 3) and xy(nb, 1) == (4, 3)
    assert out.blocked[0] and out.blocked[1]


def test_move_into_cell_being_vacated_fails(jit_step, make_bodies, actions):
    # slot 0 follows slot 1 to the right: the leader moves, the follower is blocked
    b = make_bodies(DUEL, {0: (3, 3), 1: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT, 1: RIGHT}))
    assert xy(nb, 1) == (5, 3) and xy(nb, 0) == (3, 3)
    assert out.blocked[0] and out.moved[1]


def test_2x2_move_blocked_by_a_single_wall_cell(jit_step, make_bodies, actions):
    b = make_bodies(BIG, {0: (5, 5)}, walls=[(7, 6)])  # the body's new column would be x = 7
    nb, out = run(jit_step, BIG, b, actions(BIG, {0: 3}))
    assert xy(nb, 0) == (5, 5) and out.blocked[0]
    nb, out = run(jit_step, BIG, b, actions(BIG, {0: 4}))  # down is free
    assert xy(nb, 0) == (5, 6) and out.moved[0]


def test_claim_of_a_failed_mover_does_not_block(jit_step, make_bodies, actions):
    # wolf 0 moves down onto (6,4),(7,4); wolf 1 moves right onto (6,4),(6,5) and loses (6,4);
    # wolf 2 moves left onto (6,5),(6,6): only wolf 1 wanted (6,5), and wolf 1 does not move.
    b = make_bodies(BIG, {0: (6, 2), 1: (4, 4), 2: (7, 5)})
    nb, out = run(jit_step, BIG, b, actions(BIG, {0: 4, 1: 3, 2: 1}))
    assert xy(nb, 0) == (6, 3) and xy(nb, 1) == (4, 4)
    assert xy(nb, 2) == (6, 5), "magent2 0.3.4 moves wolf 2 to (6, 5) on this layout"


# ------------------------------------------------------------------------------- attacks
def test_attack_in_range_hits(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
    assert out.attacked[0] and out.target[0] == 3
    assert out.hits[3] == 1 and out.hits.sum() == 1
    assert float(nb.hp[3]) == 1.0 and float(nb.hp[0]) == 2.0
    assert not out.moved[0] and xy(nb, 0) == (3, 3)


@pytest.mark.parametrize("act,victim", [(A_UP, (3, 2)), (A_LEFT, (2, 3)), (A_RIGHT, (4, 3)), (A_DOWN, (3, 4))])
def test_attack_offsets(jit_step, make_bodies, actions, act, victim):
    nb, out = run(jit_step, DUEL, make_bodies(DUEL, {0: (3, 3), 3: victim}), actions(DUEL, {0: act}))
    assert out.target[0] == 3


def test_attack_out_of_range_misses(jit_step, make_bodies, actions):
    # range 1 has no diagonal cells: no attack action reaches (4, 4) from (3, 3), nor (5, 3)
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 4), 4: (5, 3)})
    for act in (A_UP, A_LEFT, A_RIGHT, A_DOWN):
        nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: act}))
        assert out.attacked[0] and out.target[0] == -1
        assert out.hits.sum() == 0
        np.testing.assert_array_equal(np.asarray(nb.hp), np.asarray(b.hp))


def test_attack_on_empty_cell_and_wall_is_a_miss(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (1, 1)})
    for act in (A_UP, A_RIGHT):  # wall above, empty cell to the right
        nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: act}))
        assert out.attacked[0] and out.target[0] == -1 and out.hits.sum() == 0


def test_same_group_cannot_be_hit(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (3, 3), 1: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
    assert out.attacked[0] and out.target[0] == -1 and out.hits[1] == 0
    assert float(nb.hp[1]) == 2.0


def test_can_attack_table_is_respected(jit_step, make_bodies, actions):
    # fighters may hit targets but targets may not hit fighters
    grid = Grid(12, 12, DUEL.groups, can_attack=((False, True), (False, False)))
    b = make_bodies(grid, {0: (3, 3), 3: (4, 3)})
    nb, out = run(jit_step, grid, b, actions(grid, {0: A_RIGHT, 3: A_LEFT}))
    assert out.target[0] == 3 and out.target[3] == -1
    assert float(nb.hp[3]) == 1.0 and float(nb.hp[0]) == 2.0


def test_attacks_are_simultaneous_and_use_pre_move_positions(jit_step, make_bodies, actions):
    # both attack each other; the target also tries to step away: the hit still lands
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 3)})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT, 3: A_LEFT}))
    assert out.target[0] == 3 and out.target[3] == 0
    assert float(nb.hp[0]) == 1.0 and float(nb.hp[3]) == 1.0
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT, 3: RIGHT}))
    assert out.target[0] == 3 and xy(nb, 3) == (5, 3)


def test_damage_adds_up_over_attackers(jit_step, make_bodies, actions):
    b = make_bodies(DUEL, {0: (3, 3), 1: (5, 3), 3: (4, 3)}, hp={3: 1.0})
    nb, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT, 1: A_LEFT}))
    assert out.hits[3] == 2
    assert out.killed[3] and not bool(nb.alive[3])
    # every attacker of a victim that dies is a killer
    assert out.kills[0] == 1 and out.kills[1] == 1


# ------------------------------------------------------------------------------- hp and death
def test_death_only_below_zero_hp(jit_step, make_bodies, actions, cell):
    """hp 2, damage 1: alive at hp 1 and hp 0, dead on the 3rd hit (hp -1 < 0)."""
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 3)})
    expect = [(1.0, True), (0.0, True), (-1.0, False)]
    for k, (hp, alive) in enumerate(expect):
        b, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
        assert float(b.hp[3]) == hp, k
        assert bool(b.alive[3]) == alive and bool(out.killed[3]) == (not alive), k
        assert out.kills[0] == (0 if alive else 1)
    assert cell(DUEL, b, 4, 3) == DUEL.empty  # the dead body left the map
    assert cell(DUEL, b, 3, 3) == 0


def test_dead_bodies_cannot_act_or_be_hit(jit_step, make_bodies, actions, cell):
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 3)}, hp={3: 0.0})
    b, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
    assert not bool(b.alive[3])
    # the dead target tries to hit the fighter and to move: nothing happens
    b2, out = run(jit_step, DUEL, b, actions(DUEL, {3: A_LEFT}))
    assert not out.attacked[3] and out.target[3] == -1 and out.hits[0] == 0
    assert float(b2.hp[0]) == 2.0
    b2, out = run(jit_step, DUEL, b, actions(DUEL, {3: DOWN}))
    assert not out.moved[3] and not out.blocked[3] and xy(b2, 3) == (4, 3)
    assert cell(DUEL, b2, 4, 4) == DUEL.empty and cell(DUEL, b2, 4, 3) == DUEL.empty
    # its old cell is empty: attacking it is a miss, and another body may move in
    b2, out = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
    assert out.target[0] == -1 and out.hits[3] == 0
    b2, out = run(jit_step, DUEL, b, actions(DUEL, {0: RIGHT}))
    assert xy(b2, 0) == (4, 3) and cell(DUEL, b2, 4, 3) == 0


def test_inactive_slots_cannot_act(jit_step, make_bodies, actions, codes):
    b = make_bodies(DUEL, {0: (3, 3)})  # slots 1-5 never painted
    nb, out = run(jit_step, DUEL, b, jnp.full(DUEL.n, A_LEFT, jnp.int32))
    assert out.attacked.tolist() == [True] + [False] * 5
    nb, out = run(jit_step, DUEL, b, jnp.full(DUEL.n, DOWN, jnp.int32))
    assert out.moved.tolist() == [True] + [False] * 5
    assert (codes(DUEL, nb.map) < DUEL.n).sum() == 1


def test_positive_recovery_heals_up_to_max_hp(jit_step, make_bodies, actions):
    b = make_bodies(HUNT, {0: (3, 3), 1: (6, 6)}, hp={0: 1.8, 1: 1.0})
    nb, _ = run(jit_step, HUNT, b, actions(HUNT))
    np.testing.assert_allclose(np.asarray(nb.hp)[:2], [2.0, 1.5], rtol=1e-6)


def test_negative_recovery_starves_to_death(jit_step, make_bodies, actions, cell):
    b = make_bodies(HUNT, {2: (3, 3)}, hp={2: 1.0})
    seen = []
    for _ in range(3):
        b, out = run(jit_step, HUNT, b, actions(HUNT))
        seen.append((float(b.hp[2]), bool(b.alive[2]), bool(out.killed[2])))
    assert seen == [(0.5, True, False), (0.0, True, False), (-0.5, False, True)]
    assert cell(HUNT, b, 3, 3) == HUNT.empty


def test_kill_supply_feeds_the_killer(jit_step, make_bodies, actions, cell):
    # tiger at hp 5 kills a deer at hp 0: 5 + kill_supply 3 + step_recover -0.5 = 7.5
    b = make_bodies(HUNT, {0: (4, 3), 2: (3, 3)}, hp={0: 0.0, 2: 5.0})
    nb, out = run(jit_step, HUNT, b, actions(HUNT, {2: A_RIGHT}))
    assert out.killed[0] and out.kills[2] == 1 and out.target[2] == 0
    assert float(nb.hp[2]) == pytest.approx(7.5)
    assert cell(HUNT, nb, 4, 3) == HUNT.empty
    # a tiger hitting a survivor gains nothing
    b = make_bodies(HUNT, {0: (4, 3), 2: (3, 3)}, hp={0: 2.0, 2: 5.0})
    nb, out = run(jit_step, HUNT, b, actions(HUNT, {2: A_RIGHT}))
    assert not out.killed[0] and out.kills[2] == 0
    assert float(nb.hp[2]) == pytest.approx(4.5) and float(nb.hp[0]) == pytest.approx(1.5)


def test_kill_supply_is_capped_before_step_recover(jit_step, make_bodies, actions):
    # tiger at hp 9 (max 10) kills a deer: MAgent gives min(9 + 3, 10) - 0.5 = 9.5
    b = make_bodies(HUNT, {0: (4, 3), 2: (3, 3)}, hp={0: 0.0, 2: 9.0})
    nb, out = run(jit_step, HUNT, b, actions(HUNT, {2: A_RIGHT}))
    assert out.killed[0]
    assert float(nb.hp[2]) == pytest.approx(9.5)


# ------------------------------------------------------------------------------- 2x2 bodies
def test_2x2_body_cells(make_bodies, cell):
    b = make_bodies(BIG, {0: (5, 5)})
    cells = {(x, y) for x in range(16) for y in range(16) if cell(BIG, b, x, y) == 0}
    assert cells == {(5, 5), (6, 5), (5, 6), (6, 6)}
    idx = set(np.asarray(BIG.body_cells(jnp.asarray([[5, 5]] * BIG.n)))[0].tolist())
    assert idx == {int(BIG.flat(np.array(c))) for c in cells}


def test_2x2_attack_cells_are_the_8_edge_neighbours():
    eye = np.array([5, 5]) + WOLF.width // 2
    cells = {tuple(int(v) for v in eye + o) for o in WOLF.attacks}
    assert len(WOLF.attacks) == 8
    assert cells == {(4, 5), (4, 6), (7, 5), (7, 6), (5, 4), (6, 4), (5, 7), (6, 7)}
    assert WOLF.num_actions == 5 + 8


def test_2x2_attacks_hit_by_index(jit_step, make_bodies, actions):
    eye = np.array([5, 5]) + 1
    for k, off in enumerate(WOLF.attacks):
        victim = tuple(int(v) for v in eye + off)
        b = make_bodies(BIG, {0: (5, 5), 3: victim})
        _, out = run(jit_step, BIG, b, actions(BIG, {0: len(WOLF.moves) + k}))
        assert out.target[0] == 3, (k, victim)
        # every other attack index misses
        other = len(WOLF.moves) + (k + 1) % 8
        _, out = run(jit_step, BIG, b, actions(BIG, {0: other}))
        assert out.target[0] == -1


def test_every_cell_of_a_2x2_body_can_be_hit(jit_step, make_bodies, actions):
    # a pecker below the wolf's lower-right cell hits the wolf (hp 1 survives damage 1 at hp 0)
    for victim_cell, pecker, act in [((6, 6), (6, 7), A_UP), ((5, 5), (4, 5), A_RIGHT), ((6, 5), (7, 5), A_LEFT)]:
        b = make_bodies(BIG, {0: (5, 5), 3: pecker})
        nb, out = run(jit_step, BIG, b, actions(BIG, {3: act}))
        assert out.target[3] == 0, victim_cell
        assert float(nb.hp[0]) == 0.0


def test_view_window_side():
    assert WOLF.view_side == 10  # view 5, even width: 2 * 5 + 0
    assert BodyType("b", view_range=5).view_side == 11
    assert BodyType("b", view_range=4).view_side == 9
    assert BodyType("b", view_range=1).view_side == 3
    assert BodyType("b", width=2, view_range=4).view_side == 8


# ------------------------------------------------------------------------------- ranges
@pytest.mark.parametrize("speed,count,noop", [(1, 5, 2), (1.5, 9, 4), (2, 13, 6), (3, 29, 14)])
def test_move_counts_and_stay_index(speed, count, noop):
    b = BodyType("b", speed=speed)
    assert len(b.moves) == count
    assert b.noop == noop and tuple(b.moves[noop]) == (0, 0)
    assert (np.hypot(*b.moves.T) < speed + 1e-6).all()


def test_circle_offsets_are_row_major():
    off = circle_offsets(1.5, 0, 1)
    keys = [(dy, dx) for dx, dy in off.tolist()]
    assert keys == sorted(keys) and len(off) == 9


# ------------------------------------------------------------------------------- views
def reference_view(grid: Grid, bodies, gi: int, codes) -> np.ndarray:
    """Straightforward numpy version of the documented observation."""
    g = grid.groups[gi]
    b = g.body
    c = int(math.floor(b.view_range))
    parity = b.width % 2
    side, d = 2 * c + parity, (0.0 if parity else 0.5)
    k = len(grid.groups)
    order = [(gi + o) % k for o in range(k)]
    m = codes(grid, bodies.map)
    pos, hp, alive = np.asarray(bodies.pos), np.asarray(bodies.hp), np.asarray(bodies.alive)
    out = np.zeros((g.size, side, side, 1 + 2 * k), np.uint8)
    for s in range(g.start, g.stop):
        if not alive[s]:
            continue
        ex, ey = pos[s] + b.width // 2
        for i in range(side):
            for j in range(side):
                if math.hypot(j - c + d, i - c + d) >= b.view_range + 1e-8:
                    continue
                x, y = ex + j - c, ey + i - c
                if not (0 <= x < grid.width and 0 <= y < grid.height):
                    out[s - g.start, i, j, 0] = 255
                    continue
                code = int(m[y, x])
                if code == grid.wall:
                    out[s - g.start, i, j, 0] = 255
                elif code < grid.n:
                    h = next(q for q, grp in enumerate(grid.groups) if grp.start <= code < grp.stop)
                    ch = 1 + 2 * order.index(h)
                    out[s - g.start, i, j, ch] = 255
                    out[s - g.start, i, j, ch + 1] = np.round(255 * np.clip(hp[code] / grid.groups[h].body.hp, 0, 1))
    return out


@pytest.fixture(scope="module")
def views():
    return {(id(gr), gi): jax.jit(lambda bd, gr=gr, gi=gi: gr.view(bd, gi)) for gr in (DUEL, BIG) for gi in (0, 1)}


def test_channel_names_follow_the_view_layout():
    assert DUEL.channel_names() == ("wall", "own_presence", "own_hp", "other_presence", "other_hp")
    three = Grid(12, 12, (Group(FIGHTER, 0, 1), Group(TARGET, 1, 1), Group(PECKER, 2, 1)))
    assert three.channel_names() == ("wall", "own_presence", "own_hp", "other1_presence", "other1_hp",
                                     "other2_presence", "other2_hp")
    for g in (DUEL, BIG, three):
        assert len(g.channel_names()) == g.n_channels()


def test_view_channels_by_hand(make_bodies, views, codes):
    # fighter 0 at (1, 1) next to the border, view 3 (side 7, eye at (3, 3) of the window)
    b = make_bodies(DUEL, {0: (1, 1), 1: (2, 1), 3: (1, 3), 4: (6, 6)}, hp={1: 1.0, 3: 0.5}, walls=[(3, 2)])
    obs = np.asarray(views[(id(DUEL), 0)](b))
    assert obs.shape == (3, 7, 7, 5) and obs.dtype == np.uint8
    o = obs[0]
    assert o[3, 3, OWN] == 255 and o[3, 3, OWN_HP] == 255  # itself, full hp, own group first
    assert o[3, 4, OWN] == 255 and o[3, 4, OWN_HP] == 128  # fighter 1 at dx=+1, hp 1 of 2 -> round(127.5)
    assert o[5, 3, OTHER] == 255 and o[5, 3, OTHER_HP] == 64  # target 3 at dy=+2, hp 0.5 of 2 -> round(63.75)
    assert o[5, 3, OWN] == 0 and o[3, 4, OTHER] == 0  # groups do not leak into each other's channels
    assert o[4, 5, WALL] == 255  # the interior wall at (3, 2)
    assert o[3, 2, WALL] == 255 and o[2, 3, WALL] == 255  # border ring x = 0 and y = 0
    assert o[3, 0, WALL] == 255 and o[0, 3, WALL] == 255  # beyond the map (x = -2, y = -2) reads as wall
    assert (o[0, 0] == 0).all() and (o[6, 6] == 0).all()  # corners lie outside the circle (dist 4.24 > 3)
    assert o[..., OTHER].sum() == 255  # target 4 at (6, 6) is at dx=5: out of view
    assert (obs[2] == 0).all()  # inactive slot: all zero
    # the target's view puts targets first
    t = np.asarray(views[(id(DUEL), 1)](b))
    assert t.shape == (3, 5, 5, 5)
    assert t[0, 2, 2, OWN] == 255 and t[0, 2, 2, OWN_HP] == 64
    assert t[0, 0, 2, OTHER] == 255 and t[0, 0, 2, OTHER_HP] == 255  # fighter 0 at dy=-2 in the fighters' channels
    np.testing.assert_array_equal(obs, reference_view(DUEL, b, 0, codes))
    np.testing.assert_array_equal(t, reference_view(DUEL, b, 1, codes))


def test_view_of_2x2_body_matches_reference(make_bodies, views, codes):
    b = make_bodies(BIG, {0: (1, 1), 1: (6, 5), 2: (9, 9), 3: (5, 3), 4: (13, 13)}, hp={1: 0.0},
                    walls=[(3, 6), (8, 2), (14, 7)])
    obs = np.asarray(views[(id(BIG), 0)](b))
    assert obs.shape == (3, 10, 10, 5)
    assert obs[0, 4:6, 4:6, OWN].tolist() == [[255, 255], [255, 255]]  # own 2x2 body at the centre
    np.testing.assert_array_equal(obs, reference_view(BIG, b, 0, codes))
    np.testing.assert_array_equal(np.asarray(views[(id(BIG), 1)](b)), reference_view(BIG, b, 1, codes))


def test_dead_body_sees_nothing(jit_step, make_bodies, actions, views):
    b = make_bodies(DUEL, {0: (3, 3), 3: (4, 3)}, hp={3: 0.0})
    nb, _ = run(jit_step, DUEL, b, actions(DUEL, {0: A_RIGHT}))
    t = np.asarray(views[(id(DUEL), 1)](nb))
    assert (t[0] == 0).all()
    o = np.asarray(views[(id(DUEL), 0)](nb))
    assert o[0, ..., OTHER].sum() == 0  # and the fighter no longer sees it


# ------------------------------------------------------------------------------- spawn
CROWD = Grid(12, 12, (Group(WOLF, 0, 8), Group(PECKER, 8, 24)))


def _rejection_reference(grid, key, codes_map, active, rounds):
    """``rounds`` rounds of rejection sampling with ``place``'s draws, slots claiming in index order (numpy).

    Returns ``(pos, placed)``.
    """
    w = grid.tables["width"]
    span = np.stack([grid.width - 1 - w, grid.height - 1 - w], -1).astype(np.float32)
    occupied, placed, pos = codes_map.copy(), ~active, np.zeros((grid.n, 2), np.int32)
    for _ in range(rounds):
        if placed.all():
            break
        key, sub = jax.random.split(key)
        cand = (np.asarray(jax.random.uniform(sub, (grid.n, 2))) * span).astype(np.int32) + 1
        for s in np.flatnonzero(~placed):
            (x, y), k = cand[s], w[s]
            if (occupied[y: y + k, x: x + k] == grid.empty).all():
                occupied[y: y + k, x: x + k] = s
                pos[s], placed[s] = cand[s], True
    return pos, placed & active


def test_spawn_crowded_map_no_overlap(codes):
    """The rounds are rejection sampling in slot order: a layout that ends within them is the
    reference's; at these keys one does not (its last wolf is placed by the fallback)."""
    active = np.ones(CROWD.n, bool)
    active[[6, 7, 29, 30, 31]] = False
    walls = np.array([[2, 2], [5, 7], [9, 3], [4, 10], [10, 10]], np.int32)
    base = CROWD.add_walls(jnp.asarray(CROWD.base_map()), jnp.asarray(walls))
    spawn = jax.jit(jax.vmap(lambda k: CROWD.spawn(k, base, jnp.asarray(active))))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    maps, pos = spawn(keys)
    pos = np.asarray(pos)
    before = codes(CROWD, base)
    fallback = 0
    for k, p in zip(keys, pos, strict=True):
        want, placed = _rejection_reference(CROWD, k, before, active, SPAWN_ROUNDS)
        assert (p[placed] == want[placed]).all()
        fallback += int((placed != active).any())
    assert fallback == 1
    assert (before == CROWD.wall).sum() == 4 * 11 + 5
    widths = np.array([g.body.width for g in CROWD.groups for _ in range(g.size)])
    assert len({tuple(p.ravel()) for p in pos}) == 64  # different keys give different layouts
    for m, p in zip(maps, pos, strict=True):
        m = codes(CROWD, m)
        assert ((m == CROWD.wall) == (before == CROWD.wall)).all()  # walls untouched, nobody on them
        for s in range(CROWD.n):
            if not active[s]:
                assert (m == s).sum() == 0 and tuple(p[s]) == (0, 0)
                continue
            w = widths[s]
            x, y = p[s]
            assert 1 <= x and x + w <= CROWD.width - 1 and 1 <= y and y + w <= CROWD.height - 1
            assert (m[y: y + w, x: x + w] == s).all() and (m == s).sum() == w * w
        assert (m < CROWD.n).sum() == int((widths ** 2 * active).sum())


def _sequential_moves(grid, codes_map, pos, alive, acts):
    """Reference for moves: slots claim one after another in index order (numpy)."""
    moves = grid.tables["move"]
    widths = grid.tables["width"]
    occupied = codes_map.copy()
    claimed = np.zeros_like(codes_map, bool)
    new = pos.copy()
    for s in range(grid.n):
        a = acts[s]
        if not alive[s] or not grid.tables["is_move"][s, a]:
            continue
        w = widths[s]
        x, y = pos[s] + moves[s, a]
        if x < 0 or y < 0 or x + w > grid.width or y + w > grid.height:
            continue
        cells = occupied[y: y + w, x: x + w]
        if not ((cells == grid.empty) | (cells == s)).all() or claimed[y: y + w, x: x + w].any():
            continue
        claimed[y: y + w, x: x + w] = True
        new[s] = (x, y)
    return new


def test_moves_on_crowded_maps_match_claiming_one_slot_after_another(codes):
    """Every body of a tightly packed map moves (2x2 and 1x1 bodies), 256 layouts in one batch.

    Many moves are contested, and one layout at these keys holds a chain of contests that
    takes more than one claim round (with the first round only, its result differs).
    """
    active = np.ones(CROWD.n, bool)
    base = jnp.asarray(CROWD.base_map())
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    maps, pos = jax.jit(jax.vmap(lambda k: CROWD.spawn(k, base, jnp.asarray(active))))(keys)
    bodies = jax.vmap(lambda m, p: Bodies(map=m, pos=p, hp=jnp.ones(CROWD.n), alive=jnp.asarray(active)))(maps, pos)
    pick = np.asarray(jax.random.randint(jax.random.PRNGKey(4), (256, CROWD.n), 0, 4))
    acts = np.array([UP, LEFT, RIGHT, DOWN])[pick]
    nb, out = jax.jit(jax.vmap(CROWD.step))(bodies, jnp.asarray(acts, jnp.int32))
    contested = 0
    for e in range(256):
        want = _sequential_moves(CROWD, codes(CROWD, maps[e]), np.asarray(pos[e]), active, acts[e])
        assert (np.asarray(nb.pos[e]) == want).all(), e
        painted = codes(CROWD, CROWD.paint(base, jnp.asarray(want), jnp.asarray(active)))
        assert (codes(CROWD, nb.map[e]) == painted).all(), e
        contested += int(np.asarray(out.blocked[e]).sum() > 0)
    assert contested > 100


def _check_layouts(grid, base, maps, pos, placed, active):
    """Spawn invariants on a batch: bodies own exactly their cells, each map is the base map
    painted with the placed bodies, unplaced active bodies are off the map and fit nowhere."""
    ys, xs = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    at = np.asarray(grid.flat(np.stack([xs, ys], -1)))
    m, pos, placed = np.asarray(maps)[:, at], np.asarray(pos), np.asarray(placed)
    before = np.asarray(base)[at]
    assert not (placed & ~active).any()
    assert ((m == grid.wall) == (before == grid.wall)).all()  # walls untouched, nobody on them
    painted = jax.vmap(grid.paint, (None, 0, 0))(base, jnp.asarray(pos), jnp.asarray(placed))
    assert (m == np.asarray(painted)[:, at]).all()
    w = grid.tables["width"]
    owned = np.stack([(m == s).sum((1, 2)) for s in range(grid.n)], 1)
    assert (owned == np.where(placed, w * w, 0)).all()  # no overlaps: each placed body keeps all its cells
    inside = (pos >= 1).all(-1) & (pos + w[:, None] <= np.array([grid.width, grid.height]) - 1).all(-1)
    assert (inside | ~placed).all() and (pos[~placed] == 0).all()
    for e, s in zip(*np.nonzero(active & ~placed), strict=True):  # left out only when no w x w window is free
        free, k = m[e] == grid.empty, w[s]
        assert not any(free[j: j + k, i: i + k].all()
                       for j in range(grid.height - k + 1) for i in range(grid.width - k + 1)), (e, s)


@pytest.mark.timeout(60)
def test_spawn_on_a_packed_map_ends_and_leaves_bodies_that_fit_nowhere_off_the_map():
    """56% of the interior in bodies: a few of 512 layouts leave no free 2x2 window for the last wolf."""
    active = np.ones(CROWD.n, bool)
    base = jnp.asarray(CROWD.base_map())
    place = jax.jit(jax.vmap(lambda k: CROWD.place(k, base, jnp.asarray(active))))
    maps, pos, placed = place(jax.random.split(jax.random.PRNGKey(0), 512))
    _check_layouts(CROWD, base, maps, pos, placed, active)
    unplaced = (~np.asarray(placed)).sum(1)
    assert 0 < (unplaced > 0).sum() < 10 and unplaced.max() == 1  # one wolf, in a few layouts
    assert np.asarray(placed)[:, 8:].all()  # 1x1 bodies always find a free cell


def test_spawn_past_the_rounds_places_the_rest_where_they_fit():
    """With no random rounds every body is placed by the fallback, widest first, at random positions."""
    active = np.ones(CROWD.n, bool)
    active[[6, 30]] = False
    walls = np.array([[2, 2], [5, 7], [9, 3]], np.int32)
    base = CROWD.add_walls(jnp.asarray(CROWD.base_map()), jnp.asarray(walls))
    place = jax.jit(jax.vmap(lambda k: CROWD.place(k, base, jnp.asarray(active), max_rounds=0)))
    maps, pos, placed = place(jax.random.split(jax.random.PRNGKey(1), 32))
    assert (np.asarray(placed) == active).all()
    assert len({tuple(np.asarray(p).ravel()) for p in pos}) == 32
    _check_layouts(CROWD, base, maps, pos, placed, active)


def test_spawn_fills_a_full_map_of_1x1_bodies(codes):
    """16 bodies on 16 interior cells: 8 rounds leave up to 3 per layout, the fallback places them."""
    grid = Grid(6, 6, (Group(PECKER, 0, 16),))
    active = np.ones(grid.n, bool)
    base = jnp.asarray(grid.base_map())
    maps, pos, placed = jax.jit(jax.vmap(lambda k: grid.place(k, base, jnp.asarray(active), max_rounds=8)))(
        jax.random.split(jax.random.PRNGKey(2), 16))
    assert np.asarray(placed).all()
    _check_layouts(grid, base, maps, pos, placed, active)
    assert all((codes(grid, m) != grid.empty).all() for m in maps)


def test_grid_that_cannot_hold_its_bodies_is_refused():
    with pytest.raises(ValueError, match=r"26 bodies cover 101 cells, more than the 100 interior cells of a 12x12"):
        Grid(12, 12, (Group(WOLF, 0, 25), Group(PECKER, 25, 1)))
    with pytest.raises(ValueError, match=r"wolf bodies are 2x2 cells, larger than the 1x1 interior of a 3x3 map"):
        Grid(3, 3, (Group(WOLF, 0, 1),))
    Grid(12, 12, (Group(WOLF, 0, 25),))  # exactly full is allowed
    with pytest.raises(ValueError, match="max_rounds"):
        CROWD.place(jax.random.PRNGKey(0), jnp.asarray(CROWD.base_map()), jnp.ones(CROWD.n, bool), max_rounds=-1)


# ------------------------------------------------------------------------------- lines
def test_in_a_line(make_bodies):
    """One gap-free row or column of a group's live bodies; other groups and inactive slots do not count."""
    line = jax.jit(lambda b: DUEL.in_a_line(b, 0))
    cases = [
        ({0: (3, 5), 1: (4, 5), 2: (5, 5)}, True),  # a row, slots in any order
        ({0: (5, 5), 1: (3, 5), 2: (4, 5)}, True),
        ({0: (7, 2), 1: (7, 4), 2: (7, 3)}, True),  # a column
        ({0: (3, 5), 1: (4, 5), 2: (6, 5)}, False),  # a gap breaks the row
        ({0: (7, 2), 1: (7, 3), 2: (7, 5)}, False),  # and the column
        ({0: (3, 5), 1: (4, 5), 2: (4, 6)}, False),  # an L
        ({0: (3, 5), 1: (4, 6)}, False),  # a diagonal
        ({1: (8, 8)}, True),  # a single body is a line (as in MAgent)
        ({}, True),  # so is none
        ({0: (3, 5), 2: (4, 5)}, True),  # slot 1 inactive: the other two are a row
        ({0: (3, 5), 1: (4, 5), 3: (9, 9), 4: (3, 6)}, True),  # targets (group 1) do not count
    ]
    for pos, want in cases:
        assert bool(line(make_bodies(DUEL, pos))) == want, pos
    broken = make_bodies(DUEL, {0: (3, 5), 1: (4, 5), 2: (8, 8)})
    assert not bool(line(broken))
    assert bool(line(broken.replace(alive=broken.alive.at[2].set(False))))  # a dead body is ignored
    assert bool(DUEL.in_a_line(make_bodies(DUEL, {3: (2, 2), 4: (2, 3)}), 1))  # the other group's own line
    # 2x2 bodies line up edge to edge (top-left cells 2 apart)
    wolves = jax.jit(lambda b: BIG.in_a_line(b, 0))
    assert bool(wolves(make_bodies(BIG, {0: (2, 3), 1: (4, 3), 2: (6, 3)})))
    assert bool(wolves(make_bodies(BIG, {0: (5, 2), 1: (5, 6), 2: (5, 4)})))
    assert not bool(wolves(make_bodies(BIG, {0: (2, 3), 1: (4, 3), 2: (7, 3)})))
    assert not bool(wolves(make_bodies(BIG, {0: (2, 3), 1: (4, 4)})))
    # vmapped over a batch of layouts
    batch = [make_bodies(DUEL, pos) for pos, _ in cases[:6]]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *batch)
    got = np.asarray(jax.vmap(lambda b: DUEL.in_a_line(b, 0))(stacked))
    assert got.tolist() == [want for _, want in cases[:6]]


def test_random_cells_are_a_traced_count_of_distinct_interior_cells(codes):
    grid = Grid(7, 6, (Group(BodyType("a"), 0, 1),))
    draw = jax.jit(lambda key, count: grid.random_cells(key, 8, count))
    for seed, count in ((0, 0), (1, 3), (2, 8)):
        cells = np.asarray(draw(jax.random.PRNGKey(seed), count))
        kept, off = cells[:count], cells[count:]
        assert (off == -1).all() and len({tuple(c) for c in kept}) == count  # distinct
        assert ((kept >= 1) & (kept <= [grid.width - 2, grid.height - 2])).all()  # interior only
        walls = codes(grid, grid.add_walls(jnp.asarray(grid.base_map()), jnp.asarray(cells))) == grid.wall
        assert walls[1:-1, 1:-1].sum() == count  # the rows off the map add no wall
    every = np.concatenate([np.asarray(draw(jax.random.PRNGKey(s), 8)) for s in range(40)])
    assert len({tuple(c) for c in every}) == (grid.width - 2) * (grid.height - 2)  # every interior cell is drawn


# ----------------------------------------------------------------------------- cell kinds and regions
WADER = BodyType("wader", view_range=1)
POOL = Grid(8, 8, (Group(WADER, 0, 2), Group(BodyType("wide", width=2), 2, 1)), kinds=("water", "ball"))


def test_kind_cells_are_floor_with_their_own_view_channel(jit_step, make_bodies, actions):
    kinds = POOL.mark(jnp.asarray(POOL.base_kinds()), jnp.asarray([[3, 3], [5, 5]]), "water")
    kinds = POOL.mark(kinds, jnp.asarray([[2, 5], [-1, -1]]), "ball")  # off-map rows are left out
    b = make_bodies(POOL, {0: (3, 2), 1: (1, 1), 2: (4, 4)}).replace(kinds=kinds)
    assert POOL.channel_names()[-2:] == ("water", "ball") and POOL.n_channels() == 7
    assert np.asarray(POOL.kind_cells(kinds, "water")).sum() == 2 and POOL.kind("ball") == 2
    assert np.asarray(POOL.on_kind(b, "water")).tolist() == [False, False, True]  # the 2x2 body covers (5, 5)
    nb, out = run(jit_step, POOL, b, actions(POOL, {0: DOWN}))  # onto the water: a move like any other
    assert xy(nb, 0) == (3, 3) and out.moved[0] and np.asarray(nb.kinds).tolist() == np.asarray(kinds).tolist()
    assert np.asarray(POOL.on_kind(nb, "water")).tolist() == [True, False, True]
    assert not np.asarray(POOL.on_kind(nb.replace(alive=jnp.asarray([False, True, True])), "water"))[0]
    view = np.asarray(POOL.view(nb, 0))  # 3 x 3 circle: the four neighbours and the eye
    water, ball = view[..., 5], view[..., 6]
    assert water[0, 1, 1] == 255 and water[0].sum() == 255  # its own cell; (5, 5) is outside its view
    assert ball.sum() == 0 and (view[1, ..., 5:] == 0).all()
    cleared = POOL.mark(kinds, jnp.asarray([[3, 3]]), None)
    assert np.asarray(POOL.kind_cells(cleared, "water")).sum() == 1


def test_kind_names_are_checked():
    with pytest.raises(ValueError, match="distinct"):
        Grid(8, 8, (Group(WADER, 0, 1),), kinds=("water", "water"))
    with pytest.raises(ValueError, match="unknown cell kind 'hole'"):
        POOL.kind("hole")
    assert DUEL.base_kinds() is None and DUEL.n_channels() == 5


def test_place_and_random_cells_keep_to_a_region(codes):
    grid = Grid(9, 9, (Group(WADER, 0, 6),))
    top = np.zeros((9, 9), bool)
    top[:3] = True  # interior rows 1-2: 14 cells
    place = jax.jit(lambda k: grid.place(k, jnp.asarray(grid.base_map()), jnp.ones(6, bool), region=top))
    draw = jax.jit(lambda k: grid.random_cells(k, 5, 5, region=~top))
    for s in range(20):
        m, pos, placed = place(jax.random.PRNGKey(s))
        assert np.asarray(placed).all() and (np.asarray(pos)[:, 1] <= 2).all()
        c = codes(grid, m)
        assert (c[3:-1, 1:-1] == grid.empty).all() and (c[0] == grid.wall).all()  # the rest of the map as it was
        assert sorted(c[1:3, 1:-1].reshape(-1).tolist()).count(grid.empty) == 14 - 6
        cells = np.asarray(draw(jax.random.PRNGKey(s)))
        assert (cells[:, 1] >= 3).all() and len({tuple(x) for x in cells}) == 5
    with pytest.raises(ValueError, match="the region has 14"):
        grid.random_cells(jax.random.PRNGKey(0), 15, 3, region=top)


# ------------------------------------------------------------------------------- minimap
MINI = Grid(7, 7, (Group(WOLF, 0, 2), Group(PECKER, 2, 2)))  # slots 0-1 wolves (2x2), 2-3 peckers


def test_minimap_by_hand(make_bodies, codes):
    """7 rows/cols into 3 blocks: sizes 3, 2, 2 (``y * 3 // 7``); the wolf at (2, 1) spans two blocks."""
    b = make_bodies(MINI, {0: (2, 1), 2: (5, 5), 3: (1, 4)}, walls=[(4, 4)])  # wolf 1 inactive
    area = np.array([[9, 6, 6], [6, 4, 4], [6, 4, 4]])
    walls = np.array([[5, 2, 4], [2, 1, 2], [4, 2, 3]])  # the border ring, plus the wall at (4, 4)
    wolves = np.array([[2, 2, 0], [0, 0, 0], [0, 0, 0]])  # cells x 2-3 in column blocks 0 and 1, row block 0
    peckers = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1]])
    mm = np.asarray(jax.jit(lambda b: MINI.minimap(b, 3))(b))
    assert mm.dtype == np.float32 and mm.shape == (3, 3, 3)
    np.testing.assert_allclose(mm, np.stack([walls, wolves, peckers], -1) / area[..., None], rtol=1e-6)
    np.testing.assert_allclose(MINI.minimap(b, 1).reshape(-1), np.array([25, 4, 2]) / 49, rtol=1e-6)
    c = codes(MINI, b.map)  # side == map size: the map cell by cell
    exact = np.stack([c == MINI.wall, c < 2, (c >= 2) & (c < 4)], -1)
    np.testing.assert_array_equal(MINI.minimap(b, 7), exact.astype(np.float32))
    for bad in (0, 8, 2.5, True):
        with pytest.raises(ValueError, match="minimap side"):
            MINI.minimap(b, bad)


def test_minimap_counts_a_stacked_cell_once():
    grid = Grid(6, 6, (Group(PECKER, 0, 2), Group(TARGET, 2, 1)), capacity=2)
    pos, alive = jnp.asarray([(2, 2), (2, 2), (3, 2)]), jnp.ones(3, bool)  # both peckers on (2, 2)
    b = Bodies(map=grid.paint(jnp.asarray(grid.base_map()), pos, alive), pos=pos, hp=jnp.ones(3), alive=alive)
    mm = np.asarray(grid.minimap(b, 2))  # 3 x 3 blocks; (2, 2) and (3, 2) lie in blocks (0, 0) and (0, 1)
    np.testing.assert_allclose(mm[..., 1], [[1 / 9, 0], [0, 0]], rtol=1e-6)
    np.testing.assert_allclose(mm[..., 2], [[0, 1 / 9], [0, 0]], rtol=1e-6)

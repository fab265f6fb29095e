"""The grid engine's ``capacity`` option (``envs_jax.grid``): several 1x1 bodies on one cell.

Hand-built scenarios on stacked layouts (``make_bodies`` refuses those, so ``stacked``
paints them: ``paint`` scatter-mins with ``capacity > 1``), checked against outcomes
worked out by hand from the module docstring, and batches of random layouts and moves
checked against a reference that serves the claimants one after another in slot order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax.grid import Bodies, BodyType, Grid, Group

UP, LEFT, STAY, RIGHT, DOWN = 0, 1, 2, 3, 4

ONE = BodyType("a")  # 1x1, speed 1 (the five moves above), view range 1, no attacks
PAIR = Grid(7, 7, (Group(ONE, 0, 4),), capacity=2)
STARVER = BodyType("starver", hp=1, step_recover=-2)  # hp 1 - 2 < 0: dies in its first step
MORTAL = Grid(7, 7, (Group(STARVER, 0, 2), Group(ONE, 2, 2)), capacity=2)  # slots 0-1 starve
TWO = Grid(7, 7, (Group(BodyType("x", hp=4, step_recover=-1), 0, 2), Group(BodyType("y", hp=2), 2, 2)),
           capacity=2)


def stacked(grid: Grid, pos: dict, walls=()) -> Bodies:
    """Bodies at ``{slot: (x, y)}`` (several may share a cell); unlisted slots are inactive."""
    p = np.zeros((grid.n, 2), np.int32)
    alive = np.zeros(grid.n, bool)
    for s, at in pos.items():
        p[s], alive[s] = at, True
    m = jnp.asarray(grid.base_map())
    if len(walls):
        m = grid.add_walls(m, jnp.asarray(np.asarray(walls, np.int32).reshape(-1, 2)))
    m = grid.paint(m, jnp.asarray(p), jnp.asarray(alive))
    return Bodies(map=m, pos=jnp.asarray(p), hp=jnp.asarray(grid.tables["max_hp"]), alive=jnp.asarray(alive))


def lowest_ids(grid: Grid, codes_map: np.ndarray, pos: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """``codes_map`` without bodies, then each cell with bodies holds its lowest live slot (numpy)."""
    out = np.where(codes_map < grid.n, grid.empty, codes_map)
    for s in range(grid.n)[::-1]:
        if alive[s]:
            out[pos[s, 1], pos[s, 0]] = s
    return out


def batch_codes(grid: Grid, maps) -> np.ndarray:
    """The ``[B, height, width]`` codes of a batch of flat maps."""
    ys, xs = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    return np.asarray(maps)[:, np.asarray(grid.flat(np.stack([xs, ys], -1)))]


def step(jit_step, grid, bodies, chosen):
    acts = np.full(grid.n, STAY, np.int32)
    for s, a in chosen.items():
        acts[s] = a
    nb, out = jit_step(grid)(bodies, jnp.asarray(acts))
    return nb, jax.tree.map(np.asarray, out)


def xy(bodies, slot):
    return tuple(int(v) for v in np.asarray(bodies.pos)[slot])


# ------------------------------------------------------------------------------- moves, by hand
def test_two_movers_share_an_empty_cell_and_a_third_claimant_loses(jit_step, cell):
    b = stacked(PAIR, {0: (2, 3), 1: (4, 3), 2: (3, 2)})
    nb, out = step(jit_step, PAIR, b, {0: RIGHT, 1: LEFT, 2: DOWN})  # all three claim (3, 3)
    assert xy(nb, 0) == xy(nb, 1) == (3, 3) and xy(nb, 2) == (3, 2)
    assert out.moved[:3].tolist() == [True, True, False] and out.blocked[:3].tolist() == [False, False, True]
    assert cell(PAIR, nb, 3, 3) == 0 and cell(PAIR, nb, 3, 2) == 2
    assert cell(PAIR, nb, 2, 3) == cell(PAIR, nb, 4, 3) == PAIR.empty


@pytest.mark.parametrize("low_from_left", [True, False])
def test_a_cell_with_one_body_admits_only_the_lowest_claimant(jit_step, cell, low_from_left):
    lo, hi = ((2, 3), (4, 3)) if low_from_left else ((4, 3), (2, 3))
    b = stacked(PAIR, {2: (3, 3), 0: lo, 3: hi})
    nb, out = step(jit_step, PAIR, b, {0: RIGHT if low_from_left else LEFT, 3: LEFT if low_from_left else RIGHT})
    assert xy(nb, 0) == (3, 3) and xy(nb, 3) == hi and xy(nb, 2) == (3, 3)
    assert out.moved[0] and out.blocked[3] and not out.moved[2] and not out.blocked[2]
    assert cell(PAIR, nb, 3, 3) == 0  # the lowest occupant, no longer slot 2
    assert cell(PAIR, nb, *lo) == PAIR.empty and cell(PAIR, nb, *hi) == 3


def test_a_body_leaving_a_full_cell_makes_no_room_in_the_same_step(jit_step, cell):
    b = stacked(PAIR, {0: (3, 3), 1: (3, 3), 2: (2, 3)})
    nb, out = step(jit_step, PAIR, b, {1: RIGHT, 2: RIGHT})  # 1 leaves (3, 3) as 2 claims it
    assert xy(nb, 1) == (4, 3) and xy(nb, 2) == (2, 3) and xy(nb, 0) == (3, 3)
    assert out.moved[1] and out.blocked[2]
    assert cell(PAIR, nb, 3, 3) == 0 and cell(PAIR, nb, 4, 3) == 1 and cell(PAIR, nb, 2, 3) == 2
    nb, out = step(jit_step, PAIR, nb, {2: RIGHT})  # a step later there is room
    assert xy(nb, 2) == (3, 3) and out.moved[2] and cell(PAIR, nb, 3, 3) == 0


def test_moves_into_walls_fail(jit_step, cell):
    b = stacked(PAIR, {0: (1, 1), 1: (1, 1), 2: (4, 4), 3: (4, 4)}, walls=[(5, 4)])
    for a in (UP, LEFT):  # the border
        nb, out = step(jit_step, PAIR, b, {0: a, 1: a})
        assert xy(nb, 0) == xy(nb, 1) == (1, 1) and out.blocked[:2].all() and not out.moved.any()
        assert cell(PAIR, nb, 1, 1) == 0
    nb, out = step(jit_step, PAIR, b, {2: RIGHT, 3: RIGHT})  # an interior wall
    assert xy(nb, 2) == xy(nb, 3) == (4, 4) and out.blocked[2:].all()
    assert cell(PAIR, nb, 5, 4) == PAIR.wall and cell(PAIR, nb, 4, 4) == 2


def test_the_map_holds_the_lowest_occupant_and_empty_where_a_cell_emptied(jit_step, cell, codes):
    b = stacked(PAIR, {0: (3, 3), 1: (3, 3), 3: (2, 2)})
    assert cell(PAIR, b, 3, 3) == 0  # paint keeps the lowest slot of a stack
    nb, out = step(jit_step, PAIR, b, {0: RIGHT, 3: RIGHT})  # the lowest leaves: the cell shows slot 1
    assert cell(PAIR, nb, 3, 3) == 1 and cell(PAIR, nb, 4, 3) == 0 and cell(PAIR, nb, 3, 2) == 3
    nb, out = step(jit_step, PAIR, nb, {1: DOWN, 3: DOWN})  # 1 leaves as 3 enters: room counts 1 still there
    assert xy(nb, 1) == (3, 4) and xy(nb, 3) == (3, 3) and cell(PAIR, nb, 3, 3) == 3
    nb, out = step(jit_step, PAIR, nb, {3: LEFT})
    assert cell(PAIR, nb, 3, 3) == PAIR.empty and cell(PAIR, nb, 2, 3) == 3
    want = lowest_ids(PAIR, codes(PAIR, b.map), np.asarray(nb.pos), np.asarray(nb.alive))
    assert (codes(PAIR, nb.map) == want).all()


def test_a_death_leaves_the_co_occupants_on_the_map(jit_step, cell, codes):
    b = stacked(MORTAL, {0: (3, 3), 2: (3, 3), 1: (4, 4), 3: (1, 1)})
    assert cell(MORTAL, b, 3, 3) == 0
    nb, out = step(jit_step, MORTAL, b, {3: RIGHT})
    assert out.killed.tolist() == [True, True, False, False] and np.asarray(nb.alive).tolist() == [0, 0, 1, 1]
    assert cell(MORTAL, nb, 3, 3) == 2  # erased with its dead occupant, repainted with the living one
    assert cell(MORTAL, nb, 4, 4) == MORTAL.empty and cell(MORTAL, nb, 2, 1) == 3
    assert (codes(MORTAL, nb.map) == lowest_ids(MORTAL, codes(MORTAL, b.map), np.asarray(nb.pos),
                                                 np.asarray(nb.alive))).all()


def test_a_dead_body_makes_room_for_movers_in_the_same_step(jit_step):
    b = stacked(MORTAL, {0: (3, 3), 2: (3, 3), 3: (2, 3)})  # full, but slot 0 starves before the moves
    nb, out = step(jit_step, MORTAL, b, {3: RIGHT})
    assert out.killed[0] and out.moved[3] and xy(nb, 3) == (3, 3)


def test_a_view_of_a_stack_shows_its_lowest_slot(make_bodies):
    b = stacked(TWO, {1: (3, 3), 2: (3, 3), 0: (3, 2), 3: (3, 4)})
    b = b.replace(hp=b.hp.at[1].set(1.0))
    names = TWO.channel_names()
    own, own_hp, other = (names.index(c) for c in ("own_presence", "own_hp", "other_presence"))
    v = np.asarray(jax.jit(lambda b: TWO.view(b, 0))(b))  # slot 0 looks down at the stack
    assert v[0, 2, 1, own] == 255 and v[0, 2, 1, other] == 0 and v[0, 2, 1, own_hp] == round(255 / 4)
    v = np.asarray(TWO.view(b, 1))  # slot 3 (group y) looks up at it: the "other" group, slot 1
    assert v[1, 0, 1, own] == 0 and v[1, 0, 1, other] == 255


# ------------------------------------------------------------------------------- random batches
CROWD = Grid(6, 6, (Group(ONE, 0, 14), Group(BodyType("b"), 14, 16)), capacity=3)  # 30 bodies, 16 cells x 3


def _served_in_slot_order(grid, codes_map, pos, alive, acts):
    """Reference for stacked moves: occupancy before the step, legal claimants served one after another."""
    occupied = np.zeros((grid.height, grid.width), int)
    for s in np.flatnonzero(alive):
        occupied[pos[s, 1], pos[s, 0]] += 1
    claims = np.zeros_like(occupied)
    new = pos.copy()
    for s in range(grid.n):
        if not alive[s] or not grid.tables["is_move"][s, acts[s]]:
            continue
        x, y = pos[s] + grid.tables["move"][s, acts[s]]
        if not (0 <= x < grid.width and 0 <= y < grid.height) or codes_map[y, x] == grid.wall:
            continue
        if claims[y, x] < grid.capacity - occupied[y, x]:
            claims[y, x] += 1
            new[s] = (x, y)
    return new


def _check_stacks(grid, base_codes, m, pos, placed, cap):
    """Each map is ``base_codes`` with the lowest slot of every stack; no stack is above ``cap``."""
    for e in range(len(m)):
        counts = np.zeros((grid.height, grid.width), int)
        for s in np.flatnonzero(placed[e]):
            counts[pos[e, s, 1], pos[e, s, 0]] += 1
        assert counts.max() <= cap, e
        assert (m[e] == lowest_ids(grid, base_codes, pos[e], placed[e])).all(), e
        assert (counts[base_codes != grid.empty] == 0).all(), e  # nobody on walls or on cells taken before


def test_moves_on_crowded_maps_match_serving_claimants_in_slot_order(codes):
    walls = np.array([[2, 2], [4, 3]], np.int32)
    base = CROWD.add_walls(jnp.asarray(CROWD.base_map()), jnp.asarray(walls))
    active = np.ones(CROWD.n, bool)
    active[[5, 20]] = False
    keys = jax.random.split(jax.random.PRNGKey(5), 128)
    maps, pos, placed = jax.jit(jax.vmap(lambda k: CROWD.place(k, base, jnp.asarray(active))))(keys)
    assert (np.asarray(placed) == active).all()
    bodies = jax.vmap(lambda m, p: Bodies(map=m, pos=p, hp=jnp.ones(CROWD.n), alive=jnp.asarray(active)))(maps, pos)
    acts = np.asarray(jax.random.randint(jax.random.PRNGKey(6), (128, CROWD.n), 0, 5))
    nb, out = jax.jit(jax.vmap(CROWD.step))(bodies, jnp.asarray(acts, jnp.int32))
    base_codes = codes(CROWD, base)
    full = blocked = 0
    for e in range(128):
        before = codes(CROWD, maps[e])
        want = _served_in_slot_order(CROWD, before, np.asarray(pos[e]), active, acts[e])
        assert (np.asarray(nb.pos[e]) == want).all(), e
        assert (codes(CROWD, nb.map[e]) == lowest_ids(CROWD, before, want, active)).all(), e
        moved = (want != np.asarray(pos[e])).any(-1)
        assert (np.asarray(out.moved[e]) == moved).all()
        assert (np.asarray(out.blocked[e]) == (CROWD.tables["is_move"][np.arange(CROWD.n), acts[e]]
                                               & active & ~moved)).all()
        blocked += int(np.asarray(out.blocked[e]).sum())
        full += int(np.bincount(want[active, 1] * CROWD.width + want[active, 0]).max() == 3)
    assert blocked > 128 and full > 64  # many contests, and many full cells after the moves
    _check_stacks(CROWD, base_codes, batch_codes(CROWD, nb.map), np.asarray(nb.pos),
                  np.broadcast_to(active, (128, CROWD.n)), 3)


# ------------------------------------------------------------------------------- spawning
FULL = Grid(5, 5, (Group(ONE, 0, 20),), capacity=3)  # 20 bodies on a 3x3 interior, 27 places


def test_place_never_puts_more_than_capacity_bodies_on_a_cell(codes):
    base = jnp.asarray(FULL.base_map())
    place = jax.jit(jax.vmap(lambda k: FULL.place(k, base, jnp.ones(FULL.n, bool))))
    maps, pos, placed = place(jax.random.split(jax.random.PRNGKey(0), 64))
    assert np.asarray(placed).all()
    m = batch_codes(FULL, maps)
    _check_stacks(FULL, codes(FULL, base), m, np.asarray(pos), np.asarray(placed), 3)
    for p in np.asarray(pos):  # 20 bodies on 9 cells: some cell holds 3 (9 x 2 < 20), never more
        assert np.bincount(p[:, 1] * FULL.width + p[:, 0]).max() == 3
    assert len({tuple(np.asarray(p).ravel()) for p in pos}) == 64


def test_place_with_inactive_slots_walls_and_bodies_already_on_the_map(codes):
    """Inactive slots stay off the map; a cell that holds a body in the given map counts as full."""
    grid = Grid(6, 6, (Group(ONE, 0, 12),), capacity=2)
    base = grid.add_walls(jnp.asarray(grid.base_map()), jnp.asarray([[2, 2], [3, 3]]))
    base = base.at[grid.flat(jnp.asarray([4, 1]))].set(jnp.asarray(11, base.dtype))  # slot 11, placed earlier
    active = np.arange(grid.n) < 10
    active[3] = False
    maps, pos, placed = jax.jit(jax.vmap(lambda k: grid.place(k, base, jnp.asarray(active))))(
        jax.random.split(jax.random.PRNGKey(1), 32))
    placed, pos, m = np.asarray(placed), np.asarray(pos), batch_codes(grid, maps)
    assert (placed == active).all() and (pos[:, ~active] == 0).all()
    assert (m[:, 1, 4] == 11).all()
    _check_stacks(grid, codes(grid, base), np.where(m == 11, grid.empty, m), pos, placed, 2)


def test_place_in_a_region_stacks_inside_it(codes):
    grid = Grid(7, 7, (Group(ONE, 0, 9),), capacity=3)
    top = np.zeros((7, 7), bool)
    top[:2] = True  # interior row 1: 5 cells, 15 places
    place = jax.jit(lambda k: grid.place(k, jnp.asarray(grid.base_map()), jnp.ones(grid.n, bool), region=top))
    for s in range(8):
        m, pos, placed = place(jax.random.PRNGKey(s))
        assert np.asarray(placed).all() and (np.asarray(pos)[:, 1] == 1).all()
        c = codes(grid, m)
        assert (c[2:-1, 1:-1] == grid.empty).all() and (c[0] == grid.wall).all()  # the rest of the map as it was
        _check_stacks(grid, codes(grid, jnp.asarray(grid.base_map())), c[None], np.asarray(pos)[None],
                      np.asarray(placed)[None], 3)


def test_capacity_is_checked_at_construction():
    with pytest.raises(ValueError, match=r"capacity 2 needs 1x1 bodies, but group 'wolf' \(slots 1-2\) has 2x2"):
        Grid(12, 12, (Group(ONE, 0, 1), Group(BodyType("wolf", width=2), 1, 2)), capacity=2)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="capacity must be an int >= 1"):
            Grid(7, 7, (Group(ONE, 0, 1),), capacity=bad)
    with pytest.raises(ValueError, match=r"28 bodies cover 28 cells, more than the 9 interior cells x capacity 3"
                                         r" = 27 places of a 5x5 map"):
        Grid(5, 5, (Group(ONE, 0, 28),), capacity=3)
    Grid(5, 5, (Group(ONE, 0, 27),), capacity=3)  # exactly full is allowed
    Grid(12, 12, (Group(BodyType("wolf", width=2), 0, 25),), capacity=1)  # wide bodies are fine with capacity 1
    assert Grid(7, 7, (Group(ONE, 0, 1),)).capacity == 1
    assert Grid(7, 7, (Group(ONE, 0, 1),)) == Grid(7, 7, (Group(ONE, 0, 1),), capacity=1)
    assert Grid(7, 7, (Group(ONE, 0, 1),)) != Grid(7, 7, (Group(ONE, 0, 1),), capacity=2)

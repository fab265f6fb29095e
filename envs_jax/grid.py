"""The shared grid engine for MAgent-style worlds.

Bodies are squares of ``width`` cells on a walled map; each slot of the agent axis
belongs to one *group* (a contiguous range of slots sharing a :class:`BodyType`).
The engine keeps a padded, flat *id map* (one small integer per cell: the slot id of
the body covering it, ``WALL`` or ``EMPTY``) and offers pure functions for the steps
of a MAgent turn: attacks, damage/hp/recovery/death, moves and egocentric views.

Semantics (pinned by ``tests/test_grid.py`` and, where they coincide with MAgent,
by ``tests/test_magent_parity.py`` against the magent2 package):

* **Map.** An ``H x W`` map whose outer ring of cells is wall (so the interior is
  ``(H-2) x (W-2)``), plus random obstacle cells. Cells beyond the map read as wall.
* **Ranges** follow MAgent's ``CircleRange(radius, inner, parity)``: a square of side
  ``2*floor(r) + parity`` around the eye, cell ``(i, j)`` inside when
  ``inner - 1e-8 < |(j - c + d, i - c + d)| < r + 1e-8`` with ``c = floor(r)`` and
  ``d = 0.5`` for even parity. Moves use ``(speed, 0, 1)`` (so speed 1 gives 5 moves,
  1.5 gives 9, including "stay"), attacks ``(attack_range, width/2, width%2)`` (the
  body is excluded), views ``(view_range, 0, width%2)``. Cells are numbered row-major.
  The eye sits at ``pos + width // 2`` where ``pos`` is the body's top-left cell.
* **Actions** are ``[moves | attacks]`` per body type, as in MAgent; "stay" is the
  centre move (index 2 at speed 1, 4 at speed 1.5).
* **Order of a step**: attacks (on pre-move positions), then damage and deaths, then
  recovery (``step_recover``: positive heals up to max hp, negative starves), then
  moves. As in MAgent an agent dies only when its hp drops *below* zero.
* **Attacks are simultaneous** (deviation: MAgent resolves them one by one in a
  random order and skips attackers killed earlier in the same step). Every attack
  lands; the damage on a victim is the sum of its attackers' damage; every attacker
  of a victim that dies this step is a killer and gains the victim type's
  ``kill_supply``. An attack on an empty cell, a wall, or a group the attacker may not
  attack is a *miss*.
* **Moves are simultaneous** (deviation: MAgent moves agents one after another in
  index order, so "follow the leader" works there when the leader comes first). A
  move is a jump to ``pos + delta`` (cells in between are not checked, as in MAgent);
  it is *legal* when every destination cell is in the map, not a wall, and empty or
  the mover's own body *before anyone moves*. **Contested cells**: when legal moves
  of several agents claim a common cell, the agent with the lowest slot index gets
  it and the others stay where they are (MAgent also favours earlier agents). Swaps
  and moves into a cell that is being vacated in the same step fail.
* **Dead and inactive slots** are not on the map, cannot act and cannot be hit.
* **Spawn** (``place``/``spawn``) puts bodies on uniformly random free cells in at most
  ``SPAWN_ROUNDS`` rounds of rejection sampling; bodies still unplaced then go, widest
  first, onto a random cell among those where they fit, and a body that fits nowhere is
  left off the map (``place`` reports it). A ``Grid`` whose bodies cannot all fit its
  interior (or with a body wider than the interior) is refused at construction.
* **Capacity** (``Grid.capacity``, default 1): at most ``capacity`` bodies on one cell.
  With ``capacity > 1`` (1x1 bodies only) bodies stack: a move is legal when its cell is
  in the map and not a wall, and it succeeds while the cell has room, counting the
  bodies on it *before anyone moves* (one leaving it does not make room in the same
  step, as a cell being vacated blocks with capacity 1); the claimants of one cell are
  served in slot order, the lowest ``capacity - occupants`` win and the others stay.
  Spawns stack by the same rule (onto cells free in the map given to ``place``; the
  fallback after the rounds still uses empty cells only). The id map keeps one code per
  cell, the *lowest* slot id among its occupants, so a view shows a stacked cell as that
  slot's group (and hp), and an attack on it hits that slot. ``erase`` clears a whole
  cell (repaint the co-occupants with ``paint``; ``step`` does so itself).

Observations (``view``) are ``uint8`` with channels ``[wall, (presence, hp) for each
group starting with the observer's own, the others in cyclic order]``, as MAgent's
``group2channel``; presence is 255 and hp is ``round(255 * hp / max_hp)`` so a learner
divides by 255 to get MAgent's values. Cells outside the view circle are zero in every
channel; cells beyond the map are walls. ``Grid.channel_names`` names the channels
(``wall``, ``own_presence``, ``own_hp``, ``other_presence``, ``other_hp`` for two groups).

**Cell kinds.** A grid may name ``kinds`` of cells that are neither wall nor body (a water
source, a ball, a hole, a restaurant): ``Bodies.kinds`` is a second flat padded map, one
code per cell (0 plain, ``i + 1`` the ``i``-th kind), written with ``mark``. Kind cells are
floor: bodies walk onto them and the id map does not see them. Each kind adds one view
channel after the groups' (255 where the cell is of that kind), named after the kind, and
``on_kind`` tells which bodies stand on one. A world changes kinds as its rules say (a ball
picked up is unmarked). ``region`` masks (``bool [height, width]``) confine ``place`` and
``random_cells`` to part of the map.

**Minimap** (``minimap``, a global state for a world): the whole map pooled to ``side x side``
blocks, the fraction of each block's cells that are wall and, per group, covered by its bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.batching import while_any

Array = jax.Array

_EPS = 1e-8
SPAWN_ROUNDS = 128  # default bound on the random rounds of ``Grid.place``


def circle_offsets(radius: float, inner: float, parity: int) -> np.ndarray:
    """Cells of MAgent's ``CircleRange`` as ``(dx, dy)`` offsets, row-major, ``[K, 2]``."""
    c = int(math.floor(radius))
    side = 2 * c + parity
    d = 0.0 if parity else 0.5
    cells = []
    for i in range(side):
        for j in range(side):
            dist = math.hypot(j - c + d, i - c + d)
            if inner - _EPS < dist < radius + _EPS:
                cells.append((j - c, i - c))
    return np.asarray(cells, dtype=np.int32).reshape(-1, 2)


def square_window(pos: Array, radius: int, shape: tuple[int, int]) -> Array:
    """``bool [N, H, W]``: the cells of an ``H x W`` map within Chebyshev distance ``radius`` of each ``(x, y)``
    of ``pos [N, 2]`` (a square view on a map in absolute coordinates, rather than :meth:`Grid.view`'s
    egocentric window)."""
    ys, xs = jnp.arange(shape[0])[:, None], jnp.arange(shape[1])[None, :]
    x, y = pos[:, 0, None, None], pos[:, 1, None, None]
    return (jnp.abs(xs - x) <= radius) & (jnp.abs(ys - y) <= radius)


def view_window(radius: float, parity: int) -> tuple[int, np.ndarray]:
    """Side of the square view and the boolean circle mask ``[side, side]``."""
    c = int(math.floor(radius))
    side = 2 * c + parity
    d = 0.0 if parity else 0.5
    ii, jj = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    dist = np.hypot(jj - c + d, ii - c + d)
    return side, dist < radius + _EPS


def _mix(x: Array) -> Array:
    """MurmurHash3's 32-bit finalizer (a bijection of ``uint32`` that scrambles every bit)."""
    x = (x ^ (x >> 16)) * jnp.uint32(0x85EBCA6B)
    x = (x ^ (x >> 13)) * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


@dataclass(frozen=True)
class BodyType:
    """Static parameters of one kind of body (MAgent's agent type)."""

    name: str
    width: int = 1
    hp: float = 1.0
    speed: float = 1.0
    view_range: float = 1.0
    attack_range: float = 0.0
    damage: float = 0.0
    step_recover: float = 0.0
    kill_supply: float = 0.0

    def __post_init__(self) -> None:
        for f in ("view_range", "attack_range", "speed", "damage"):
            if getattr(self, f) < 0:
                raise ValueError(f"{self.name}.{f} must be >= 0, got {getattr(self, f)}")
        if self.width < 1:
            raise ValueError(f"{self.name}.width must be >= 1, got {self.width}")
        if self.hp <= 0:
            raise ValueError(f"{self.name}.hp must be > 0, got {self.hp}")

    @property
    def moves(self) -> np.ndarray:
        """Move deltas ``[M, 2]`` by action index (the centre cell is "stay")."""
        return circle_offsets(self.speed, 0.0, 1)

    @property
    def attacks(self) -> np.ndarray:
        """Attack cells ``[A, 2]`` as offsets from the eye, by attack index."""
        if self.attack_range <= 0:
            return np.zeros((0, 2), np.int32)
        return circle_offsets(self.attack_range, self.width / 2, self.width % 2)

    @property
    def num_actions(self) -> int:
        return len(self.moves) + len(self.attacks)

    @property
    def noop(self) -> int:
        """Index of the "stay" move."""
        return int(np.flatnonzero((self.moves == 0).all(1))[0])

    @property
    def view_side(self) -> int:
        return view_window(self.view_range, self.width % 2)[0]

    @property
    def body(self) -> np.ndarray:
        """Cells of the body ``[width*width, 2]`` relative to ``pos``."""
        w = self.width
        return np.asarray([(x, y) for y in range(w) for x in range(w)], np.int32)


@dataclass(frozen=True)
class Group:
    """A contiguous range of slots ``[start, start + size)`` sharing one body type."""

    body: BodyType
    start: int
    size: int

    @property
    def stop(self) -> int:
        return self.start + self.size


@struct.dataclass
class Bodies:
    """Dynamic state of every slot: the id map and the bodies on it."""

    map: Array  # [Hp * Wp] slot id / WALL / EMPTY, flat and padded
    pos: Array  # [N, 2] int32 (x, y) of the top-left body cell
    hp: Array  # [N] float32
    alive: Array  # [N] bool
    kinds: Array | None = None  # [Hp * Wp] uint8 cell kind codes, flat and padded (None: a grid without kinds)


@struct.dataclass
class Outcome:
    """What happened during one engine step (inputs to a world's reward rules)."""

    attacked: Array  # [N] bool: the slot chose an attack action
    target: Array  # [N] int32: slot hit by the attack, -1 for none or a miss
    hits: Array  # [N] int32: attacks received
    killed: Array  # [N] bool: died this step (by attacks or starvation)
    kills: Array  # [N] int32: victims this slot helped kill
    moved: Array  # [N] bool: the body changed cell
    blocked: Array  # [N] bool: a move was chosen but failed


@dataclass(frozen=True)
class Grid:
    """Static description of a grid world's geometry and bodies; methods are pure.

    ``can_attack[g][h]`` says whether group ``g`` may hit group ``h`` (defaults to
    "every other group"); ``kinds`` names the cell kinds (module docstring); ``capacity``
    is the most bodies one cell holds (module docstring; above 1 every body must be 1x1,
    and the id map shows a shared cell's lowest slot). Every slot may be active at once,
    so the bodies of all slots must fit the interior: a body wider than it, a total body
    area above its cell count times ``capacity``, or a ``capacity`` that is not an int
    ``>= 1`` is a ``ValueError``.
    """

    height: int
    width: int
    groups: tuple[Group, ...]
    can_attack: tuple[tuple[bool, ...], ...] | None = None
    kinds: tuple[str, ...] = ()
    capacity: int = 1
    pad: int = field(init=False)

    def __post_init__(self) -> None:
        if self.height < 3 or self.width < 3:
            raise ValueError(f"map_size must be >= 3, got {self.height}x{self.width}")
        cap = self.capacity
        if not isinstance(cap, int) or isinstance(cap, bool) or cap < 1:
            raise ValueError(f"capacity must be an int >= 1, got {cap!r}")
        if cap > 1:
            for g in self.groups:
                if g.body.width != 1:
                    raise ValueError(f"capacity {cap} needs 1x1 bodies, but group {g.body.name!r} (slots {g.start}-"
                                     f"{g.stop - 1}) has {g.body.width}x{g.body.width} bodies")
        reach = 1
        for g in self.groups:
            b = g.body
            reach = max(reach, int(math.floor(b.view_range)) + b.width, int(math.ceil(b.speed)) + b.width,
                        int(math.ceil(b.attack_range)) + b.width)
        object.__setattr__(self, "pad", reach)
        inner_h, inner_w = self.height - 2, self.width - 2
        for g in self.groups:
            if g.body.width > min(inner_h, inner_w):
                raise ValueError(f"{g.body.name} bodies are {g.body.width}x{g.body.width} cells, larger than the"
                                 f" {inner_w}x{inner_h} interior of a {self.width}x{self.height} map")
        area = sum(g.size * g.body.width ** 2 for g in self.groups)
        if area > inner_h * inner_w * cap:
            per = f" x capacity {cap} = {inner_h * inner_w * cap} places" if cap > 1 else ""
            raise ValueError(f"{self.n} bodies cover {area} cells, more than the {inner_h * inner_w} interior cells"
                             f"{per} of a {self.width}x{self.height} map")
        if len(set(self.kinds)) != len(self.kinds) or len(self.kinds) > 254:
            raise ValueError(f"cell kinds must be distinct names (at most 254), got {self.kinds!r}")
        if self.can_attack is None:
            n = len(self.groups)
            object.__setattr__(
                self, "can_attack", tuple(tuple(g != h for h in range(n)) for g in range(n))
            )

    # ----- static tables ---------------------------------------------------------
    @property
    def n(self) -> int:
        return sum(g.size for g in self.groups)

    @property
    def wall(self) -> int:
        return self.n

    @property
    def empty(self) -> int:
        return self.n + 1

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.n + 2 <= 255 else np.int16 if self.n + 2 <= 32767 else np.int32)

    @property
    def stride(self) -> int:
        return self.width + 2 * self.pad

    @property
    def cells(self) -> int:
        """Length of the flat map: padded map, then a block of empty "void" rows."""
        return (self.height + 2 * self.pad + self._void_rows) * self.stride

    @property
    def _void_rows(self) -> int:
        return 2 * max(int(math.floor(g.body.view_range)) + 1 for g in self.groups) + 1

    @property
    def void(self) -> int:
        """Flat index whose view window is all empty: where dead observers look."""
        return (self.height + 2 * self.pad + self._void_rows // 2) * self.stride + self.stride // 2

    @cached_property
    def tables(self) -> dict[str, np.ndarray]:
        """Static per-slot tables: action -> move delta / attack offset, body cells, ..."""
        n_act = max(g.body.num_actions for g in self.groups)
        move = np.zeros((self.n, n_act, 2), np.int32)
        att = np.zeros((self.n, n_act, 2), np.int32)
        is_att = np.zeros((self.n, n_act), bool)
        is_move = np.zeros((self.n, n_act), bool)
        owner, cell_off = [], []
        f32 = lambda fn: np.concatenate([np.full(g.size, fn(g.body), np.float32) for g in self.groups])
        for g in self.groups:
            b, s = g.body, slice(g.start, g.stop)
            m, a = b.moves, b.attacks
            move[s, : len(m)] = m
            is_move[s, : len(m)] = (m != 0).any(1)
            att[s, len(m): len(m) + len(a)] = a
            is_att[s, len(m): len(m) + len(a)] = True
            owner.append(np.repeat(np.arange(g.start, g.stop), len(b.body)))
            cell_off.append(np.tile(b.body, (g.size, 1)))
        eye = np.concatenate([np.full(g.size, g.body.width // 2, np.int32) for g in self.groups])
        action = np.concatenate([move, att + eye[:, None, None], is_att[..., None], is_move[..., None]], -1)
        group = np.concatenate([np.full(g.size, i, np.int32) for i, g in enumerate(self.groups)])
        hittable = np.zeros((len(self.groups), self.n + 2), bool)  # [attacker's group, cell code]: a body it may hit
        hittable[:, : self.n] = np.asarray(self.can_attack, bool)[:, group]
        return dict(move=move, is_move=is_move, action=action.astype(np.int32), hittable=hittable,
                    owner=np.concatenate(owner).astype(np.int32), cell_off=np.concatenate(cell_off), group=group,
                    width=np.concatenate([np.full(g.size, g.body.width, np.int32) for g in self.groups]),
                    damage=f32(lambda b: b.damage), max_hp=f32(lambda b: b.hp),
                    recover=f32(lambda b: b.step_recover), supply=f32(lambda b: b.kill_supply))

    @cached_property
    def mortal(self) -> bool:
        """Whether any body can ever lose hp (otherwise damage and death are skipped)."""
        return any(not self.hp_is_constant(i) or g.body.step_recover < 0 for i, g in enumerate(self.groups))

    # ----- maps ------------------------------------------------------------------
    def flat(self, xy: Array) -> Array:
        """Flat padded-map index of ``(x, y)`` coordinates ``[..., 2]``."""
        return (xy[..., 1] + self.pad) * self.stride + xy[..., 0] + self.pad

    def base_map(self) -> np.ndarray:
        """The padded map with border walls and nothing else (numpy constant)."""
        hp, wp = self.height + 2 * self.pad, self.stride
        m = np.full((hp + self._void_rows, wp), self.wall, self.dtype)
        m[self.pad + 1: self.pad + self.height - 1, self.pad + 1: self.pad + self.width - 1] = self.empty
        m[hp:] = self.empty
        return m.reshape(-1)

    def unpad(self, m: Array) -> Array:
        """The ``[height, width]`` map of cell codes without padding (numpy or jax)."""
        p = self.pad
        return m[: (self.height + 2 * p) * self.stride].reshape(-1, self.stride)[p: p + self.height, p: p + self.width]

    def write(self, m: Array, xy: Array, value: int) -> Array:
        """Set the cells at ``xy [K, 2]`` of a flat padded map to ``value`` (coordinates outside the map are
        ignored)."""
        inside = ((xy >= 0) & (xy < jnp.array([self.width, self.height]))).all(-1)
        return m.at[jnp.where(inside, self.flat(xy), self.cells)].set(jnp.asarray(value, m.dtype), mode="drop")

    def add_walls(self, m: Array, xy: Array) -> Array:
        """Write wall cells at ``xy [K, 2]`` (coordinates outside the map are ignored)."""
        return self.write(m, xy, self.wall)

    # ----- cell kinds --------------------------------------------------------------
    def kind(self, name: str) -> int:
        """The code of cell kind ``name`` in ``Bodies.kinds``."""
        if name not in self.kinds:
            raise ValueError(f"unknown cell kind {name!r}; this grid has {self.kinds!r}")
        return self.kinds.index(name) + 1

    def base_kinds(self) -> np.ndarray | None:
        """The kind map with no kind cells (numpy constant), or None for a grid without kinds."""
        return np.zeros(self.cells, np.uint8) if self.kinds else None

    def mark(self, kinds: Array, xy: Array, name: str | None) -> Array:
        """Make the cells at ``xy [K, 2]`` of kind ``name`` (None: plain again); outside the map is ignored."""
        return self.write(kinds, xy, 0 if name is None else self.kind(name))

    def kind_cells(self, kinds: Array, name: str) -> Array:
        """``bool [height, width]``: the cells of kind ``name``."""
        return self.unpad(kinds) == self.kind(name)

    def on_kind(self, state: Bodies, name: str) -> Array:
        """``bool [N]``: a live body covers a cell of kind ``name``."""
        cells = state.kinds[self.body_cells(state.pos)] == self.kind(name)  # [N, w*w]
        return cells.any(-1) & state.alive

    def random_walls(self, key: Array, n_walls: int) -> Array:
        """``n_walls`` uniformly random interior cells (duplicates possible), ``[K, 2]``."""
        lo = jnp.array([1, 1])
        hi = jnp.array([self.width - 1, self.height - 1])
        return jax.random.randint(key, (n_walls, 2), lo, hi, dtype=jnp.int32)

    def random_cells(self, key: Array, k: int, count: Array, region: np.ndarray | None = None) -> Array:
        """``count`` (traced, at most ``k``) distinct uniformly random interior cells, ``[k, 2]``: the first ``count``
        rows; the others ``(-1, -1)``, off the map (``write`` leaves them out). ``region`` (a static ``bool
        [height, width]``) limits the draw to its interior cells."""
        cells = np.argwhere(self.interior(region))[:, ::-1].astype(np.int32)  # (x, y) row-major
        if k > len(cells):
            raise ValueError(f"{k} distinct cells asked for, the region has {len(cells)}")
        idx = jax.lax.top_k(jax.random.uniform(key, (len(cells),)), k)[1]  # a random order's first k
        return jnp.where((jnp.arange(k) < count)[:, None], jnp.asarray(cells)[idx], -1)

    def interior(self, region: np.ndarray | None = None) -> np.ndarray:
        """``bool [height, width]``: the interior cells (inside the border), within ``region`` if given."""
        inner = np.zeros((self.height, self.width), bool)
        inner[1:-1, 1:-1] = True
        if region is None:
            return inner
        region = np.asarray(region, bool)
        if region.shape != inner.shape:
            raise ValueError(f"region of shape {region.shape}, the map is {inner.shape}")
        return inner & region

    def cells_of(self, pos: Array) -> Array:
        """Flat map index of every body cell, ``[K]`` (``tables["owner"]`` gives the slot)."""
        t = self.tables
        return self.flat(self.per_cell(pos) + t["cell_off"])

    def body_cells(self, pos: Array) -> Array:
        """Flat map indices of each slot's body cells, ``[N, wmax*wmax]`` (narrow bodies repeat a cell)."""
        wmax = max(g.body.width for g in self.groups)
        full = np.asarray([(x, y) for y in range(wmax) for x in range(wmax)], np.int32)
        off = np.minimum(full[None], self.tables["width"][:, None, None] - 1)
        return self.flat(pos[:, None, :] + off)

    def per_cell(self, x: Array) -> Array:
        """Each slot's row of ``x [N, ...]`` once per body cell, ``[K, ...]`` (``x[tables["owner"]]``).

        Built by broadcasting, which XLA fuses into its consumers; the gather by
        ``owner`` it replaces is a loop of its own on CPU.
        """
        parts = [jnp.repeat(x[g.start: g.stop], g.body.width ** 2, axis=0) for g in self.groups]
        return jnp.concatenate(parts) if len(parts) > 1 else parts[0]

    def all_cells(self, flags: Array) -> Array:
        """Per-slot AND of a per-cell boolean ``[K] -> [N]``."""
        out, k = [], 0
        for g in self.groups:
            w2 = g.body.width ** 2
            out.append(flags[k: k + g.size * w2].reshape(g.size, w2).all(1))
            k += g.size * w2
        return jnp.concatenate(out)

    def _scatter(self, m: Array, pos: Array, mask: Array, value: Array | int, op: str = "set") -> Array:
        """Write ``value`` (per slot, or a constant) into the body cells of the slots in ``mask``."""
        idx = jnp.where(self.per_cell(mask), self.cells_of(pos), self.cells)
        val = jnp.asarray(value, m.dtype)
        val = self.per_cell(val) if val.ndim else val
        return getattr(m.at[idx], op)(val, mode="drop")

    def _after(self, m: Array, x: Array) -> Array:
        """``m`` unchanged, but only once ``x`` is computed (a write past its end that is dropped).

        XLA updates a buffer in place only when every read of its old value is known
        to come first; reads with no data path to the write make it copy the whole map
        (two copies per step, the larger part of a step's time at the paper's scale).
        """
        return m.at[self.cells].set(jnp.max(x).astype(m.dtype), mode="drop")

    def paint(self, m: Array, pos: Array, alive: Array) -> Array:
        """Write every live body's slot id into the map (with ``capacity > 1`` a scatter-min: a shared cell
        gets its lowest slot)."""
        return self._scatter(m, pos, alive, jnp.arange(self.n), "min" if self.capacity > 1 else "set")

    def erase(self, m: Array, pos: Array, mask: Array) -> Array:
        """Clear the cells of the bodies in ``mask`` (with ``capacity > 1`` the whole cell: ``paint`` the
        co-occupants that stay)."""
        return self._scatter(m, pos, mask, self.empty)

    def _claim(self, m: Array, pos: Array, want: Array, vacate: Array | None = None) -> tuple[Array, Array]:
        """Move the ``want`` slots onto the cells at ``pos`` where those are all free (or their own) and uncontested.

        Contested cells go to the lowest slot, exactly as if slots claimed one after
        another in index order: claims are a scatter-min of slot ids into the free cells
        of the map (where ``EMPTY`` is the largest code); a slot that is the lowest
        claimant of all its cells wins, one that meets a winner on a cell loses, and the
        rest claim again without the losers. Single-cell bodies settle in one round, and
        so do nearly all moves of wider bodies (a loser may hold other cells: a chain of
        such contests takes more rounds).

        The claims are written into ``m`` itself, so XLA updates the map in place
        instead of copying it: a winner's claims are its new cells, and afterwards the
        losers' claims and the winners' cells at ``vacate`` (their old positions) that
        their new bodies do not cover are cleared. Returns ``(map, won)``.
        """
        t = self.tables
        owner, own = t["owner"], t["owner"].astype(m.dtype)
        cells = self.cells_of(pos)
        here = m[cells]
        free = here == self.empty
        ok = want & self.all_cells(free | (here == own))

        def round_(m, open_, won, cells, free):
            m = m.at[jnp.where(self.per_cell(open_ | won) & free, cells, self.cells)].min(own, mode="drop")
            claims = m[cells].astype(jnp.int32)
            won = won | (open_ & self.all_cells(claims == owner))
            beaten = ~self.all_cells(~won[jnp.minimum(claims, self.n - 1)] | (claims == owner) | (claims >= self.n))
            return m, open_ & ~won & ~beaten, won, claims, cells, free

        def again(carry):  # take the last round's claims back (they are all on free cells), claim without the losers
            m, open_, won, claims, cells, free = carry
            taken = free & (claims < self.n)  # (depends on the round, so XLA does not hoist it out of the loop)
            m = m.at[jnp.where(taken, cells, self.cells)].set(jnp.asarray(self.empty, m.dtype), mode="drop")
            return round_(m, open_, won, cells, free)

        carry = round_(m, ok, jnp.zeros_like(ok), cells, free)
        if any(g.body.width > 1 for g in self.groups):  # once settled, another round changes nothing read below
            carry = while_any(lambda c: c[1].any(), again, carry)
        m, _, won, claims, _, _ = carry
        lost = free & (claims < self.n) & ~won[jnp.minimum(claims, self.n - 1)]  # a loser's claim on a free cell
        clear = jnp.where(lost, cells, self.cells)
        if vacate is not None:  # winners' old cells outside their new bodies (a winner has no lost claims)
            off = self.per_cell(vacate - pos) + t["cell_off"]
            left = ((off < 0) | (off >= t["width"][owner][:, None])).any(-1)
            clear = jnp.where(self.per_cell(won) & left, self.cells_of(vacate), clear)
        m = m.at[clear].set(jnp.asarray(self.empty, m.dtype), mode="drop")
        return m, won

    def occupancy(self, pos: Array, present: Array) -> Array:
        """``int32 [cells]``: the ``present`` 1x1 bodies at ``pos`` per cell of the flat padded map."""
        return jnp.zeros(self.cells, jnp.int32).at[jnp.where(present, self.flat(pos), self.cells)].add(1, mode="drop")

    def _claim_stacked(self, m: Array, dest: Array, want: Array, pos: Array, present: Array) -> tuple[Array, Array]:
        """``_claim`` for ``capacity > 1`` (1x1 bodies): move the ``want`` slots to ``dest [N, 2]`` where there is room.

        A claim is legal when ``dest`` is in the map and not a wall. The room of a cell is
        ``capacity`` less the ``present`` bodies on it at ``pos`` (before anyone moves:
        one leaving still counts), and its legal claimants are served in slot order, so
        the lowest ``room`` of them win. The map is rebuilt where it changed: the cells
        that the ``present`` winners leave are cleared, then every ``present`` body and
        winner scatter-mins its slot id into its cell (``EMPTY`` is the largest code, so
        this also restores the co-occupants of a cleared cell, and those of the bodies
        ``step`` erased on death). Claimants that are not ``present`` (``place``) have no
        old cell. Ranks come from a pairwise ``[N, N]`` comparison. Returns ``(map, won)``.
        """
        n = self.n
        slot = jnp.arange(n)
        inside = ((dest >= 0) & (dest < jnp.array([self.width, self.height]))).all(-1)
        cell = jnp.where(inside, self.flat(dest), 0)  # flat index 0 is a padding wall
        ok = want & inside & (m[cell] != self.wall)
        here = self.flat(pos)
        room = self.capacity - self.occupancy(pos, present)[cell]
        ahead = (cell[:, None] == cell[None, :]) & ok[None, :] & (slot[None, :] < slot[:, None])  # [claimant, rival]
        won = ok & (ahead.sum(1) < room)
        m = m.at[jnp.where(won & present, here, self.cells)].set(jnp.asarray(self.empty, m.dtype), mode="drop")
        new = jnp.where(won, cell, here)
        m = m.at[jnp.where(present | won, new, self.cells)].min(slot.astype(m.dtype), mode="drop")
        return m, won

    def place(self, key: Array, m: Array, active: Array, max_rounds: int = SPAWN_ROUNDS,
              region: np.ndarray | None = None) -> tuple[Array, Array, Array]:
        """Place the ``active`` bodies on random free cells without overlap; always ends.

        Up to ``max_rounds`` (a static int) rounds of parallel rejection sampling: every
        unplaced body draws a cell, those whose cells are free and uncontested are placed
        (lowest slot wins a contest). Bodies still unplaced after the last round are placed
        one by one, widest group first and by slot within a group, each on a random position
        among those where it fits. A body that fits nowhere is left off the map (no cells
        in ``m``, ``pos = (0, 0)``, ``placed`` false); a 1x1 body fits while a free cell is
        left. A spawn that ends within the rounds draws nothing more.
        Returns ``(map with bodies, pos, placed)``; inactive slots get ``pos = (0, 0)`` and
        ``placed`` false, so ``(active & ~placed).sum()`` counts the bodies left out. With ``region``
        (a static ``bool [height, width]``) bodies are placed inside it only. With ``capacity > 1`` the
        rounds stack bodies (``_claim_stacked``, room counted from the bodies placed so far) on the cells
        that are empty in ``m`` as given; the fallback puts a body on an empty cell only.
        """
        if not isinstance(max_rounds, int) or isinstance(max_rounds, bool) or max_rounds < 0:
            raise ValueError(f"max_rounds must be an int >= 0, got {max_rounds!r}")
        if region is not None:  # the cells outside read as wall while placing, then are restored
            outside = np.ones((self.height + 2 * self.pad + self._void_rows, self.stride), bool)
            p = self.pad
            outside[p: p + self.height, p: p + self.width] = ~self.interior(region)
            outside = jnp.asarray(outside.reshape(-1))
            placed_map, pos, placed = self.place(key, jnp.where(outside, jnp.asarray(self.wall, m.dtype), m), active,
                                                 max_rounds)
            return jnp.where(outside, m, placed_map), pos, placed
        return _place(self, key, m, active, max_rounds)

    def _place(self, key: Array, m: Array, active: Array, max_rounds: int) -> tuple[Array, Array, Array]:
        """``place`` on the whole map (traced through the jitted :data:`_place`)."""
        width = jnp.asarray(self.tables["width"])
        span = jnp.stack([self.width - 1 - width, self.height - 1 - width], -1)

        if self.capacity > 1:
            free = m == self.empty  # cells that already hold bodies (of slots not placed here) count as full
            active = jnp.asarray(active)

        def round_(carry):
            key, m, pos, placed, r = carry
            key, sub = jax.random.split(key)
            cand = (jax.random.uniform(sub, (self.n, 2)) * span).astype(jnp.int32) + 1
            if self.capacity > 1:  # inactive slots are done at (0, 0): not present, so never counted
                m, won = self._claim_stacked(m, cand, ~placed & free[self.flat(cand)], pos, placed & active)
            else:
                m, won = self._claim(m, cand, ~placed)
            return key, m, jnp.where(won[:, None], cand, pos), placed | won, r + 1

        pos, done = jnp.zeros((self.n, 2), jnp.int32), ~active
        if max_rounds:
            init = (key, m, pos, done, jnp.zeros((), jnp.int32))
            key, m, pos, done, _ = jax.lax.while_loop(lambda c: ~c[3].all() & (c[4] < max_rounds), round_, init)
        m, pos, done = self._place_left(key, m, pos, done)  # its loops run no step when every body is placed
        return m, pos, done & active

    def _place_left(self, key: Array, m: Array, pos: Array, done: Array) -> tuple[Array, Array, Array]:
        """Place each slot not ``done`` on a random position where it fits, widest group first.

        A slot takes the fitting position with the largest hash of (position, the slot's
        random seed): a random draw inside the loop would be slow to compile.
        """
        seed = jax.random.bits(key, (self.n,), jnp.uint32)
        for g in sorted(self.groups, key=lambda g: -g.body.width):
            w = g.body.width
            fw = self.width - w + 1
            body = jnp.asarray(g.body.body)

            def try_one(carry, g=g, w=w, fw=fw, body=body):
                m, pos, done, todo = carry
                s = g.start + jnp.argmax(todo)
                free = (self.unpad(m) == self.empty).astype(jnp.int32)
                fit = jax.lax.reduce_window(free, 1, jax.lax.min, (w, w), (1, 1), "VALID").reshape(-1) > 0
                h = _mix(jnp.arange(fit.size, dtype=jnp.uint32) ^ seed[s])
                at = jnp.argmax(jnp.where(fit, h | jnp.uint32(1 << 31), h >> 1))  # a fitting one if any
                ok = fit[at]
                xy = jnp.stack([at % fw, at // fw]).astype(jnp.int32)
                m = m.at[jnp.where(ok, self.flat(xy + body), self.cells)].set(s.astype(m.dtype), mode="drop")
                pos = pos.at[s].set(jnp.where(ok, xy, pos[s]))
                return m, pos, done.at[s].set(ok), todo.at[s - g.start].set(False)

            m, pos, done, _ = jax.lax.while_loop(lambda c: c[3].any(), try_one, (m, pos, done, ~done[g.start: g.stop]))
        return m, pos, done

    def spawn(self, key: Array, m: Array, active: Array, max_rounds: int = SPAWN_ROUNDS) -> tuple[Array, Array]:
        """``place`` without the ``placed`` mask: ``(map with bodies, pos)``.

        For worlds whose bodies always fit (1x1 bodies with a free cell each); a world
        with wider bodies uses ``place`` and keeps unplaced bodies inactive.
        """
        m, pos, _ = self.place(key, m, active, max_rounds)
        return m, pos

    # ----- one engine step -------------------------------------------------------
    def step(self, state: Bodies, actions: Array) -> tuple[Bodies, Outcome]:
        """Resolve one turn: attacks, damage and deaths, recovery, moves."""
        t = {k: jnp.asarray(v) for k, v in self.tables.items()}
        n = self.n
        slot = jnp.arange(n)
        alive = state.alive
        a = jnp.clip(actions.astype(jnp.int32), 0, t["move"].shape[1] - 1)
        act = t["action"][slot, a]  # one gather: [move dx, dy, attacked cell dx, dy from pos, is attack, is move]
        is_att = act[:, 4].astype(bool) & alive
        is_move = act[:, 5].astype(bool) & alive
        m = state.map

        # attacks (pre-move positions)
        cell = self.flat(state.pos + act[:, 2:4])
        tid = m[jnp.where(is_att, cell, 0)].astype(jnp.int32)
        hit = is_att & t["hittable"][t["group"], tid]
        target = jnp.where(hit, tid, -1)
        m = self._after(m, target)  # the attacks have read the map: from here on it is written in place
        tgt = jnp.where(hit, tid, n)
        hits = jnp.zeros(n + 1, jnp.int32).at[tgt].add(1)[:n]

        hp, killed, kills = state.hp, jnp.zeros(n, bool), jnp.zeros(n, jnp.int32)
        if self.mortal:  # damage, kills, recovery
            hp = hp - jnp.zeros(n + 1, jnp.float32).at[tgt].add(t["damage"])[:n]
            slain = alive & (hp < 0)
            killer = jnp.where(hit & slain[jnp.minimum(tgt, n - 1)], slot, n)
            kills = jnp.zeros(n + 1, jnp.int32).at[killer].add(1)[:n]
            supply = jnp.zeros(n + 1, jnp.float32).at[killer].add(t["supply"][jnp.minimum(tgt, n - 1)])[:n]
            still = alive & ~slain
            hp = jnp.minimum(hp + supply, t["max_hp"])  # kill supply is capped first, then recovery (as MAgent)
            hp = jnp.where(still, jnp.minimum(hp + t["recover"], t["max_hp"]), hp)
            killed = slain | (still & (hp < 0))
            alive = alive & ~killed
            m = self.erase(m, state.pos, killed)

        # moves (simultaneous; the lowest slot wins a contested cell, the lowest ``room`` when bodies stack)
        dest = state.pos + act[:, :2]
        mover = is_move & alive
        if self.capacity > 1:  # also repaints the co-occupants of the bodies erased above
            m, won = self._claim_stacked(m, dest, mover, state.pos, alive)
        else:
            m, won = self._claim(m, dest, mover, vacate=state.pos)
        pos = jnp.where(won[:, None], dest, state.pos)

        out = Outcome(attacked=is_att, target=target, hits=hits, killed=killed, kills=kills,
                      moved=won, blocked=mover & ~won)
        return Bodies(map=m, pos=pos, hp=hp, alive=alive, kinds=state.kinds), out

    def hp_is_constant(self, gi: int) -> bool:
        """True when group ``gi``'s hp can never change (so its hp channel is static)."""
        b = self.groups[gi].body
        hurt = any(self.can_attack[g][gi] and self.groups[g].body.damage > 0 and self.groups[g].body.attacks.size
                   for g in range(len(self.groups)))
        return b.step_recover == 0 and not hurt

    def positions(self, state: Bodies, gi: int) -> Array:
        """Eye cells of group ``gi``'s slots scaled to ``[0, 1]`` by the map size, ``float32 [size, 2]`` (0 if dead)."""
        g = self.groups[gi]
        eye = (state.pos[g.start: g.stop] + g.body.width // 2).astype(jnp.float32)
        scale = jnp.asarray([self.width - 1, self.height - 1], jnp.float32)
        return jnp.where(state.alive[g.start: g.stop, None], eye / scale, 0.0)

    # ----- views -----------------------------------------------------------------
    def view(self, state: Bodies, gi: int) -> Array:
        """Egocentric views of group ``gi``'s slots, ``uint8 [size, V, V, C]``."""
        g = self.groups[gi]
        b = g.body
        side, circle = view_window(b.view_range, b.width % 2)
        c = int(math.floor(b.view_range))
        # each view is one [side, side] slice of the 2-D map (twice as fast as a gather of its cells)
        rows = state.map.reshape(-1, self.stride)
        eye = state.pos[g.start: g.stop] + b.width // 2 + self.pad - c  # top-left (x, y) in the padded map
        void = jnp.asarray([self.void % self.stride - c, self.void // self.stride - c])
        top = jnp.where(state.alive[g.start: g.stop, None], eye, void)
        ids = jax.vmap(lambda t: jax.lax.dynamic_slice(rows, (t[1], t[0]), (side, side)))(top).reshape(g.size, -1)
        # a table maps each cell code to its channels (a gather is the fastest way on CPU)
        see = circle.reshape(-1)
        ids = jnp.where(see, ids, jnp.asarray(self.empty, ids.dtype))
        table = np.zeros((self.n + 2, 1 + 2 * len(self.groups)), np.uint8)  # the kinds come after
        table[self.wall, 0] = 255
        k = len(self.groups)
        dynamic = []
        for off in range(k):
            h = self.groups[(gi + off) % k]
            table[h.start: h.stop, 1 + 2 * off: 3 + 2 * off] = 255
            if not self.hp_is_constant((gi + off) % k):
                dynamic.append((h, 2 + 2 * off))
        table = jnp.asarray(table)
        if dynamic:
            hp255 = jnp.round(255 * jnp.clip(state.hp / self.tables["max_hp"], 0, 1)).astype(jnp.uint8)
            for h, ch in dynamic:
                table = table.at[h.start: h.stop, ch].set(hp255[h.start: h.stop])
        obs = table.at[ids].get(mode="promise_in_bounds")
        if self.kinds:
            krows = state.kinds.reshape(-1, self.stride)
            codes = jax.vmap(lambda t: jax.lax.dynamic_slice(krows, (t[1], t[0]), (side, side)))(top)
            codes = jnp.where(see, codes.reshape(g.size, -1), 0)
            kinds = jnp.arange(1, len(self.kinds) + 1, dtype=codes.dtype)
            obs = jnp.concatenate([obs, jnp.where(codes[..., None] == kinds, 255, 0).astype(jnp.uint8)], -1)
        return obs.reshape(g.size, side, side, self.n_channels())

    def n_channels(self) -> int:
        return 1 + 2 * len(self.groups) + len(self.kinds)

    def channel_names(self) -> tuple[str, ...]:
        """Names of the view's channels: ``wall``, then ``own_presence``, ``own_hp`` and the other
        groups' ``other_presence``, ``other_hp`` (``other1_...``, ``other2_...`` in cyclic order with
        more than two groups), then one per cell kind, named after it."""
        k = len(self.groups)
        teams = ["own"] + (["other"] if k == 2 else [f"other{off}" for off in range(1, k)])
        return ("wall", *(f"{t}_{what}" for t in teams for what in ("presence", "hp")), *self.kinds)

    # ----- global state --------------------------------------------------------------
    def minimap(self, state: Bodies, side: int) -> Array:
        """The whole map pooled to ``side x side`` blocks, ``float32 [side, side, 1 + len(groups)]`` (MAgent's minimap).

        Channel 0 is the fraction of a block's cells that are wall (the border included), channel ``1 + g`` the
        fraction covered by group ``g``'s live bodies (a stacked cell counts for the slot the id map shows). Row
        ``y`` goes to block ``y * side // height``, column ``x`` to ``x * side // width``: blocks split the map as
        evenly as they can, and ``side == height == width`` gives the map cell by cell. The walls are summed
        over static slices of the id map, the bodies scatter-added from their cells (cheap: one pass over the map).
        """
        if not isinstance(side, int) or isinstance(side, bool) or not 1 <= side <= min(self.height, self.width):
            raise ValueError(f"minimap side must be an int in [1, {min(self.height, self.width)}], got {side!r}")
        rows, cols = (np.arange(n) * side // n for n in (self.height, self.width))  # each row's / column's block

        def pool(x: Array, blocks: np.ndarray) -> Array:  # sums of x over the blocks of its first axis
            edge = np.searchsorted(blocks, np.arange(side + 1))
            return jnp.stack([x[a:b].sum(0, dtype=jnp.int32) for a, b in zip(edge[:-1], edge[1:], strict=True)])

        walls = pool(pool(self.unpad(state.map) == self.wall, rows).T, cols).T
        t = self.tables
        xy = self.per_cell(state.pos) + t["cell_off"]  # every body cell, counted where the id map shows its slot
        shown = (state.map[self.flat(xy)] == t["owner"]).astype(jnp.int32)
        block = jnp.asarray(rows)[xy[:, 1]] * side + jnp.asarray(cols)[xy[:, 0]]
        bodies = jnp.zeros((side * side, len(self.groups)), jnp.int32).at[block, t["group"][t["owner"]]].add(shown)
        counts = jnp.concatenate([walls.reshape(-1, 1), bodies], -1).reshape(side, side, -1)
        area = np.bincount(rows)[:, None, None] * np.bincount(cols)[None, :, None]
        return counts / area.astype(np.float32)

    # ----- line detection ----------------------------------------------------------
    def in_a_line(self, state: Bodies, gi: int) -> Array:
        """Whether group ``gi``'s live bodies stand in one line, ``bool []`` (MAgent's ``in_a_line`` event).

        A line is one column (every body at the same x, their rows contiguous) or one row
        (the same y, contiguous columns): a single segment with no gap. Fewer than two live
        bodies always form a line, as in MAgent. Dead and inactive slots are ignored.
        Bodies never overlap, so a shared column whose top-left cells span ``(k - 1) * width``
        rows holds ``k`` bodies edge to edge (with ``capacity > 1`` a stack of bodies is no
        line). Deviation: MAgent compares the top-left cells' span with ``k - 1`` whatever
        the width, so wider bodies never line up there.
        """
        g = self.groups[gi]
        pos = state.pos[g.start: g.stop]
        alive = state.alive[g.start: g.stop]
        big = jnp.iinfo(jnp.int32).max
        span = jnp.where(alive[:, None], pos, -big).max(0) - jnp.where(alive[:, None], pos, big).min(0)
        k = alive.sum()
        full = (k - 1) * g.body.width
        column = (span[0] == 0) & (span[1] == full)
        row = (span[1] == 0) & (span[0] == full)
        return (k < 2) | column | row


# ``place`` traced once per grid and argument shapes (grids are hashable): a program traces a world's reset many
# times (AutoReset's branches, every level of vmap), and batching the placement's loops was most of that tracing.
# Inside a program the call is inlined, so the compiled program is the same.
_place = jax.jit(Grid._place, static_argnums=(0, 4))

"""Intersection: highway-env's four-way intersection with a priority road, in pure JAX (continuous space).

The world of the yield-intersection paper (``SPEC.md`` section 4), rebuilt from highway-env 1.10.1's
``intersection_env.py`` (``MultiAgentIntersectionEnv``) with the same road, vehicle model, controllers,
rewards and observation. Units: metres, seconds, radians, m/s; x to the east, y to the south (highway-env's
screen axes), headings from the +x axis towards +y.

Road (highway-env's ``_make_road``, 20 fixed lanes, all 4 m wide with a 10 m/s speed limit): four
approaches ``c = 0..3`` (south, west, north, east; corner ``c`` is corner 0 turned by ``c * 90`` degrees).
Each has an incoming lane ``o_c -> ir_c`` (100 m, ending 11 m from the centre), a right turn (arc of radius
9), a left turn (arc of radius 13), a straight crossing (22 m) and an exit lane ``il_c -> o_c`` (100 m).
Priorities: 3 on the horizontal road (west/east) for straight and right turns, 1 on the vertical road,
left turns one less. A vehicle follows a route of three lanes (incoming, turn, exit), precomputed as a table.

Vehicles (highway-env's ``Vehicle.step``): 5 x 2 m rectangles with a kinematic bicycle model, simulated at
``simulation_frequency`` (15 Hz): slip ``beta = atan(tan(delta) / 2)``, position ``+= v (cos, sin)(h + beta)
dt``, heading ``+= v sin(beta) / 2.5 dt``, speed ``+= a dt`` (|v| held below 40 m/s).

Agents (``n_agents`` controlled vehicles, default 4, in slots ``0..n_max-1``; agent ``i`` starts on approach
``i % 4`` at ``60 + 5 N(1, 1)`` m along its incoming lane, at the speed limit 10 m/s, aimed at target speed
9 m/s) decide at ``policy_frequency`` (1 or 5 Hz); one decision covers ``simulation_frequency //
policy_frequency`` substeps. Actions ``Discrete(3)``, highway-env's ``DiscreteMetaAction`` (longitudinal):

* 0 SLOWER / 2 FASTER: speed index ``= nearest index of the current speed in target_speeds (0, 4.5, 9)``
  ``-1`` / ``+1``, clipped; the target speed becomes that entry. 1 IDLE keeps the target (any other value
  acts as IDLE). Inactive slots may only take IDLE (the no-op);
* every substep, the controller tracks the target: acceleration ``(v* - v) / 0.6``; steering by
  highway-env's cascade on the followed lane (lateral gain 1/0.6 to a heading reference clipped to 45
  degrees, 0.1 s look-ahead, heading gain 1/0.2, steering clipped to 60 degrees); the followed lane moves to
  the next lane of the route 2.5 m before its end.

Collisions (highway-env's ``handle_collisions``, after every substep, pairs in slot order): vehicle
rectangles that overlap (separating-axis test) crash both; rectangles that will overlap within the next
substep at constant velocity get pushed apart by half the minimum translation each and crash on that next
substep. A crashed vehicle brakes (``a = -v``, no steering) until the decision step ends.

Rewards (highway-env's ``_agent_reward``, per agent that acted): ``collision_reward * crashed (-5) +
high_speed_reward * clip((v - 7) / (9 - 7), 0, 1) (reward_speed_range) + arrived_reward * arrived (+1)``,
replaced by ``arrived_reward`` when arrived, times ``on_road`` (within 2 m of its nearest lane), optionally
mapped from ``[collision_reward, arrived_reward]`` to ``[0, 1]`` (``normalize_reward``). An agent has
arrived when its nearest lane (distance plus heading error, highway-env's ``get_closest_lane_index``) is an
exit lane and it is at least 25 m along it.

Leaving and episode end: at the end of a decision step every agent that crashed or arrived leaves (inactive,
zero observation, last reward on that step) while the others play on; the episode terminates when no agent
is left and is truncated after ``max_steps = duration * policy_frequency`` decisions (13 s: 13 or 65). ``info``:
the agents that ``arrived`` and ``crashed`` on the step, and ``success``: 1 on the last step of an episode in
which no agent crashed (its episode sum is 1 or 0, its mean over episodes the success rate).

Observation (highway-env's ``KinematicObservation`` with intersection-v0's settings), ``float32
[vehicles_count (15), 7]``, channels ``presence, x, y, vx, vy, cos_h, sin_h``: row 0 the agent itself, then
up to 14 vehicles on the road closer than 200 m and not more than 10 m behind along the agent's nearest lane
(``see_behind`` False), nearest first by that along-lane distance (``order="shuffled"``: those rows in a
random order, as highway-env shuffles them), absent rows zero. x and y are mapped from [-100, 100] m, vx and
vy (``v (cos h, sin h)``) from [-20, 20] m/s, to [-1, 1] and clipped; presence and cos/sin are raw;
coordinates are absolute (``absolute=False``: the other rows relative to the agent before scaling). Global
state: the seven scaled features of every vehicle slot (zero when absent), ``[N * 7]``. ``TimeStep.pos``:
the agents' ``((x, y) + 100) / 200`` clipped to [0, 1] (``pos_extent`` 200 m).

Destinations (``destination``): ``"o0".."o3"`` an exit node shared by every agent (highway-env's default
``"o1"``; the route is highway-env's breadth-first path, so an agent whose own approach is that node takes
the first turn of that path: with 4 agents and ``"o1"``, agent 0 turns left, 1 right into o0, 2 right,
3 goes straight); ``"left"``, ``"right"``, ``"straight"`` the same turn for every agent; ``"random"``
highway-env's ``destination=None``: each agent's exit node drawn from o1, o2, o3 per episode.

Traffic (off in the paper's 4-agent world: ``initial_vehicle_count`` 0, ``spawn_probability`` 0): other
vehicles in ``max_others`` slots after the agents, driven by highway-env's ``IDMVehicle`` with the
intersection's parameters (jam distance 7 m, time gap 1.5 s, acceleration 6 and comfortable braking 3 m/s^2,
exponent U[3.5, 4.5] per vehicle, acceleration clipped to 6 m/s^2, target speed its start speed and the
speed limit after yielding), the leader being the nearest vehicle ahead on its nearest lane. highway-env's
``RegulatedRoad`` runs every 7 substeps (2 Hz): predicting every vehicle 0.25..2.75 s ahead along its route
at constant speed, a pair whose 7.5 x 1.8 m boxes meet has a conflict; the one on the lower-priority lane (on
equal priority, the one behind) yields (target speed 0 until the next check) if it is an other vehicle
(agents never yield). At reset, ``initial_vehicle_count - 1`` candidates at ``linspace(0, 80)[k] + 5 + N(0,
1)`` m on random approaches with random other exits, at ``8 + N(0, 1)`` m/s, each kept with probability 0.6
unless within 15 m of a vehicle; then 3 s of traffic simulation; then the "challenger" (``challenger``,
default on with initial traffic) going straight at 65 m at 8 m/s; other vehicles within 20 m of an agent
are removed. From the second decision on, before simulating, other vehicles 80 m along their exit lane
leave and one vehicle spawns with ``spawn_probability`` at ``5 + N(0, 1)`` m on a random approach (same
rules).

Deviations from highway-env (everything else follows its code, constants and order of operations):

* agents that crash or arrive leave and the episode goes on (the paper's multi-agent world); highway-env
  ends the episode at the first crash, keeps arrived vehicles driving and pays +1 again every further step.
  Other vehicles that crash are removed at the end of the decision step (highway-env leaves wrecks);
* vehicles that left are not seen, hit or followed by anyone;
* ``max_steps`` is ``duration * policy_frequency``; highway-env adds ``1 / policy_frequency`` to a float
  clock, which at 5 Hz reaches 13 only on decision 66;
* highway-env's ``MultiAgentIntersectionEnv`` replaces the observation and action configs by bare defaults
  (5 vehicles, relative [presence, x, y, vx, vy], target speeds 20-30 m/s), which the paper does not use;
  every agent here gets intersection-v0's observation and target speeds;
* other vehicles live in ``max_others`` fixed slots (a spawn with no free slot is skipped); random draws
  come from JAX keys, not highway-env's generator; the ego-removes-ego quirk at reset (highway-env drops
  an earlier agent within 20 m of a later one from the road when more than 4 agents share approaches) and
  its skipping of some neighbours while removing vehicles near an agent are not reproduced; ties in the
  leader and yield searches go to the lower slot;
* float32 by default (highway-env computes in float64); the code is dtype-agnostic and runs in float64 under
  ``jax.enable_x64`` (``tests/test_intersection_parity.py`` measures the agreement in both: 1e-13 m in float64,
  3e-5 m over an episode in float32, more where a car brakes to a stop, which makes the steering ill-conditioned).

Batching: without traffic a vmapped episode equals the single one bit for bit; with traffic they agree to float
rounding (XLA fuses the batched program's multiply-adds differently), so the contract's ``small`` world has none.

The optimal return is not known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.batching import when_any, when_some
from envs_jax.core import Array, Env, Step, View, agent_range, build_config, check_int, check_number, draw_count

SLOWER, IDLE, FASTER = 0, 1, 2
FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")

# vehicles and controllers (highway_env/vehicle/kinematics.py, controller.py)
LENGTH, WIDTH = 5.0, 2.0
MAX_SPEED = 40.0
TAU_ACC, TAU_HEADING, TAU_LATERAL = 0.6, 0.2, 0.6
TAU_PURSUIT = 0.5 * TAU_HEADING
KP_A, KP_HEADING, KP_LATERAL = 1 / TAU_ACC, 1 / TAU_HEADING, 1 / TAU_LATERAL
MAX_STEERING = np.pi / 3
DIAGONAL = float(np.sqrt(LENGTH**2 + WIDTH**2))

# road (intersection_env.py::_make_road)
LANE_WIDTH = 4.0
SPEED_LIMIT = 10.0
EXIT_DISTANCE = 25.0  # has_arrived
PERCEPTION_DISTANCE = 5.0 * MAX_SPEED
X_RANGE, V_RANGE = 100.0, 20.0  # intersection-v0's features_range: x, y in [-100, 100], vx, vy in [-20, 20]

# other vehicles (behavior.py::IDMVehicle as _make_vehicles sets it; regulation.py::RegulatedRoad)
IDM_ACC_MAX, IDM_COMFORT_ACC_MAX, IDM_COMFORT_ACC_MIN = 6.0, 6.0, -3.0
IDM_DISTANCE_WANTED, IDM_TIME_WANTED = 7.0, 1.5
IDM_DELTA_RANGE = (3.5, 4.5)
INITIAL_SPAWN_PROBABILITY = 0.6  # _make_vehicles' candidates use _spawn_vehicle's default, not the config
REGULATION_FREQUENCY = 2
PREDICTION_TIMES = np.arange(0.25, 3, 0.25)  # is_conflict_possible's horizon 3 s, step 0.25 s
WARMUP_SECONDS = 3
MEETING_PAIRS = 32  # pairs tested one by one in the yield rule, at most (more: all pairs are tested)
CLOSE_PAIRS = 16  # the same in the collision pass
TIE_DISTANCE = 1e-3  # m: front distances this close count as equal (head-on) in the yield rule


# ----------------------------------------------------------------------------- the road as tables
class Lanes(NamedTuple):
    """The 20 lanes in highway-env's network order (per corner: incoming, right, left, straight, exit)."""

    arc: np.ndarray  # [L] bool: circular arc (else straight)
    start: np.ndarray  # [L, 2] straight: start point
    direction: np.ndarray  # [L, 2] straight: unit direction
    heading: np.ndarray  # [L] straight: heading
    center: np.ndarray  # [L, 2] arc: centre
    radius: np.ndarray  # [L] arc: radius (1 for straight lanes)
    phase: np.ndarray  # [L] arc: start phase
    turn: np.ndarray  # [L] arc: +1 clockwise (in highway-env's sense), -1 otherwise
    length: np.ndarray  # [L]
    priority: np.ndarray  # [L] int
    exit: np.ndarray  # [L] bool: an il_c -> o_c lane


def build_lanes() -> Lanes:
    """highway-env's ``_make_road`` as numpy tables (the same float64 arithmetic)."""
    lw = LANE_WIDTH
    right_r = lw + 5
    left_r = right_r + lw
    outer = right_r + lw / 2
    access = 50 + 50
    rows = []

    def straight(a, b, priority, is_exit=False):
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = np.linalg.norm(b - a)
        rows.append(dict(arc=False, start=a, direction=(b - a) / length, heading=np.arctan2(b[1] - a[1], b[0] - a[0]),
                         center=np.zeros(2), radius=1.0, phase=0.0, turn=1.0, length=length, priority=priority,
                         exit=is_exit))

    def arc(center, radius, phase0, phase1, clockwise, priority):
        turn = 1.0 if clockwise else -1.0
        rows.append(dict(arc=True, start=np.zeros(2), direction=np.array([1.0, 0.0]), heading=0.0,
                         center=np.asarray(center, float), radius=float(radius), phase=phase0, turn=turn,
                         length=radius * (phase1 - phase0) * turn, priority=priority, exit=False))

    for corner in range(4):
        angle = np.radians(90 * corner)
        priority = 3 if corner % 2 else 1
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        straight(rot @ np.array([lw / 2, access + outer]), rot @ np.array([lw / 2, outer]), priority)
        arc(rot @ np.array([outer, outer]), right_r, angle + np.radians(180), angle + np.radians(270), True, priority)
        arc(rot @ np.array([-left_r + lw / 2, left_r - lw / 2]), left_r, angle + np.radians(0),
            angle + np.radians(-90), False, priority - 1)
        straight(rot @ np.array([lw / 2, outer]), rot @ np.array([lw / 2, -outer]), priority)
        straight(rot @ np.flip([lw / 2, outer], axis=0), rot @ np.flip([lw / 2, access + outer], axis=0), priority,
                 is_exit=True)
    return Lanes(*(np.asarray([r[f] for r in rows]) for f in Lanes._fields))


LANES = build_lanes()
TURNS = ("right", "left", "straight")  # lane offsets 1, 2, 3 within a corner; exits c - 1, c + 1, c + 2


def _exit_lane(corner: int) -> int:
    """Index of the exit lane ``il_corner -> o_corner`` (built with corner + 1)."""
    return 5 * ((corner + 1) % 4) + 4


def route_for_turn(origin: int, turn: int) -> list[int]:
    """Lane ids (incoming, turn, exit) of approach ``origin`` taking ``TURNS[turn]``."""
    exit_corner = (origin + (-1, 1, 2)[turn]) % 4
    return [5 * origin, 5 * origin + 1 + turn, _exit_lane(exit_corner)]


def first_turn(origin: int, goal: int) -> int:
    """The turn highway-env's ``plan_route_to("o<goal>")`` takes from approach ``origin``: the first step of its
    breadth-first path (sorted neighbours), also when the goal is the agent's own approach."""
    graph: dict[str, list[str]] = {}
    for c in range(4):
        graph.setdefault(f"o{c}", []).append(f"ir{c}")
        graph.setdefault(f"ir{c}", []).extend(f"il{(c + d) % 4}" for d in (-1, 1, 2))
        graph.setdefault(f"il{(c - 1) % 4}", []).append(f"o{(c - 1) % 4}")
    start, target = f"ir{origin}", f"o{goal}"
    queue = [(start, [start])]
    while queue:
        node, path = queue.pop(0)
        for nxt in sorted(k for k in graph[node] if k not in path):
            if nxt == target:
                exit_corner = int(path[1][2:]) if len(path) > 1 else int(nxt[2:])
                return [(origin - 1) % 4, (origin + 1) % 4, (origin + 2) % 4].index(exit_corner)
            queue.append((nxt, [*path, nxt]))
    raise ValueError(f"no route from {start} to {target}")  # pragma: no cover - the graph is connected


ROUTE_BY_TURN = np.asarray([[route_for_turn(c, k) for k in range(3)] for c in range(4)], np.int32)  # [4, 3, 3]
ROUTE_BY_GOAL = np.asarray([[route_for_turn(c, first_turn(c, g)) for g in range(4)] for c in range(4)], np.int32)


# ----------------------------------------------------------------------------- lane geometry (jnp)
def _tab(name: str) -> Array:
    return jnp.asarray(getattr(LANES, name))


def wrap_to_pi(x: Array) -> Array:
    return jnp.mod(x + jnp.pi, 2 * jnp.pi) - jnp.pi


def not_zero(x: Array, eps: float = 1e-2) -> Array:
    return jnp.where(jnp.abs(x) > eps, x, jnp.where(x >= 0, eps, -eps))


def lane_local(lane: Array, pos: Array) -> tuple[Array, Array]:
    """(longitudinal, lateral) coordinates of ``pos [..., 2]`` on ``lane [...]`` (highway-env's local_coordinates)."""
    d = _tab("direction")[lane]
    delta = pos - _tab("start")[lane]
    s_line = delta[..., 0] * d[..., 0] + delta[..., 1] * d[..., 1]
    r_line = delta[..., 0] * -d[..., 1] + delta[..., 1] * d[..., 0]
    dc = pos - _tab("center")[lane]
    phase, radius, turn = _tab("phase")[lane], _tab("radius")[lane], _tab("turn")[lane]
    phi = phase + wrap_to_pi(jnp.arctan2(dc[..., 1], dc[..., 0]) - phase)
    s_arc = turn * (phi - phase) * radius
    r_arc = turn * (radius - jnp.sqrt(dc[..., 0] ** 2 + dc[..., 1] ** 2))
    arc = _tab("arc")[lane]
    return jnp.where(arc, s_arc, s_line), jnp.where(arc, r_arc, r_line)


def lane_position(lane: Array, s: Array, r: Array | float = 0.0) -> Array:
    """World position ``[..., 2]`` of lane coordinates ``(s, r)`` (highway-env's ``position``)."""
    d = _tab("direction")[lane]
    start = _tab("start")[lane]
    line = jnp.stack([start[..., 0] + s * d[..., 0] + r * -d[..., 1], start[..., 1] + s * d[..., 1] + r * d[..., 0]],
                     -1)
    radius, turn, center = _tab("radius")[lane], _tab("turn")[lane], _tab("center")[lane]
    phi = turn * s / radius + _tab("phase")[lane]
    rr = radius - r * turn
    circle = jnp.stack([center[..., 0] + rr * jnp.cos(phi), center[..., 1] + rr * jnp.sin(phi)], -1)
    return jnp.where(_tab("arc")[lane][..., None], circle, line)


def lane_heading(lane: Array, s: Array) -> Array:
    """Lane heading at longitudinal ``s`` (arcs keep turning beyond their ends, as highway-env's ``heading_at``)."""
    turn = _tab("turn")[lane]
    phi = turn * s / _tab("radius")[lane] + _tab("phase")[lane]
    return jnp.where(_tab("arc")[lane], phi + jnp.pi / 2 * turn, _tab("heading")[lane])


def closest_lane(pos: Array, heading: Array) -> Array:
    """Index of the nearest lane by ``|lateral| + distance beyond the ends + |heading error|`` (first on ties)."""
    lanes = jnp.arange(len(LANES.length))
    s, r = lane_local(lanes, pos[..., None, :])
    err = jnp.abs(wrap_to_pi(heading[..., None] - lane_heading(lanes, s)))
    dist = jnp.abs(r) + jnp.maximum(s - _tab("length"), 0) + jnp.maximum(-s, 0) + err
    return jnp.argmin(dist, axis=-1).astype(jnp.int32)


def box_corners(pos: Array, heading: Array, length: float = LENGTH, width: float = WIDTH) -> Array:
    """Corners ``[..., 4, 2]`` of vehicle rectangles in highway-env's ``polygon`` order."""
    local = jnp.asarray([[-length / 2, -width / 2], [-length / 2, width / 2], [length / 2, width / 2],
                         [length / 2, -width / 2]])
    c, s = jnp.cos(heading)[..., None], jnp.sin(heading)[..., None]
    x = c * local[:, 0] - s * local[:, 1] + pos[..., None, 0]
    y = s * local[:, 0] + c * local[:, 1] + pos[..., None, 1]
    return jnp.stack([x, y], -1)


def _interval_distance(min_a, max_a, min_b, max_b):
    return jnp.where(min_a < min_b, min_b - max_a, min_a - max_b)


def _dot(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def polygons_intersecting(a: Array, b: Array, disp_a: Array, disp_b: Array) -> tuple[Array, Array, Array]:
    """highway-env's ``are_polygons_intersecting`` on rectangles ``[..., 4, 2]``: (intersecting, will intersect
    within the displacements, minimum translation pushing ``a`` away from ``b``)."""
    def normals(p):
        e = jnp.roll(p, -1, axis=-2) - p
        n = jnp.stack([-e[..., 1], e[..., 0]], -1)
        return n / jnp.linalg.norm(n, axis=-1, keepdims=True)

    axes = jnp.concatenate([normals(a), normals(b)], -2)  # [..., 8, 2]
    pa = jnp.einsum("...kd,...pd->...kp", axes, a)
    pb = jnp.einsum("...kd,...pd->...kp", axes, b)
    min_a, max_a, min_b, max_b = pa.min(-1), pa.max(-1), pb.min(-1), pb.max(-1)
    intersecting = (_interval_distance(min_a, max_a, min_b, max_b) <= 0).all(-1)
    vp = jnp.einsum("...kd,...d->...k", axes, disp_a - disp_b)
    min_a, max_a = jnp.where(vp < 0, min_a + vp, min_a), jnp.where(vp < 0, max_a, max_a + vp)
    dist = _interval_distance(min_a, max_a, min_b, max_b)
    will = (dist <= 0).all(-1)
    k = jnp.argmin(jnp.abs(dist), axis=-1)
    axis = jnp.take_along_axis(axes, k[..., None, None], -2)[..., 0, :]
    centre = a.mean(-2) - b.mean(-2)
    axis = jnp.where(((centre * axis).sum(-1) > 0)[..., None], axis, -axis)
    gap = jnp.abs(jnp.take_along_axis(dist, k[..., None], -1))
    return intersecting, will, gap * axis


def rotated_rectangles_intersect(p1, h1, p2, h2, length: float, width: float) -> Array:
    """highway-env's ``rotated_rectangles_intersect`` (corners, mid-edges or centre of one box inside the
    other), with its ``point_in_rotated_rectangle``, which turns the point by ``+heading``."""
    hl, hw = length / 2, width / 2
    local = jnp.asarray([[-hl, -hw], [-hl, hw], [hl, hw], [hl, -hw], [0, 0], [-hl, 0], [hl, 0], [0, -hw], [0, hw]])

    def corner_inside(pa, ha, pb, hb):
        c, s = jnp.cos(ha)[..., None], jnp.sin(ha)[..., None]
        x = c * local[:, 0] - s * local[:, 1] + pa[..., None, 0] - pb[..., None, 0]
        y = s * local[:, 0] + c * local[:, 1] + pa[..., None, 1] - pb[..., None, 1]
        cb, sb = jnp.cos(hb)[..., None], jnp.sin(hb)[..., None]
        u, v = cb * x - sb * y, sb * x + cb * y
        return ((-hl <= u) & (u <= hl) & (-hw <= v) & (v <= hw)).any(-1)

    return corner_inside(p1, h1, p2, h2) | corner_inside(p2, h2, p1, h1)


def on_pairs(candidate: Array, test: Any, data: Any, limit: int) -> Any:
    """``test(data, i, j)`` for the pairs ``candidate [n, n]`` marks, scattered into ``[n, n, ...]`` arrays (zero
    elsewhere). The few candidate pairs of a step are gathered (up to ``limit``) and tested one by one; where there
    are more, every pair is tested. The pairwise rules check only the pairs a cheap test found near each other."""
    n = candidate.shape[0]

    def every(candidate, data):
        i, j = jnp.meshgrid(jnp.arange(n), jnp.arange(n), indexing="ij")
        return jax.tree.map(lambda r: jnp.where(candidate.reshape(n, n, *[1] * (r.ndim - 2)), r, jnp.zeros_like(r)),
                            test(data, i, j))

    def scatter(r):
        return jnp.zeros((n, n, *r.shape[1:]), r.dtype).at[i, j].set(r, mode="drop")

    i, j = jnp.nonzero(candidate, size=limit, fill_value=n)  # past the end: dropped by the scatter
    few = jax.tree.map(scatter, test(data, jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)))
    return when_any(candidate.sum() > limit, every, few, candidate, data)


def _meet(data: tuple[Array, Array, Array], i: Array, j: Array) -> Array:
    """``is_conflict_possible``'s test: at some time ``t`` with ``near[i, j, t]`` the boxes of ``i`` and ``j``
    (1.5 x the length, 0.9 x the width) at their predicted poses ``p [n, T, 2]``, ``h [n, T]`` meet."""
    near, p, h = data
    return (near[i, j] & rotated_rectangles_intersect(p[i], h[i], p[j], h[j], 1.5 * LENGTH, 0.9 * WIDTH)).any(-1)


def _sat(data: tuple[Array, Array], i: Array, j: Array) -> tuple[Array, Array, Array]:
    """``are_polygons_intersecting(i, j)`` for the boxes ``corners [n, 4, 2]`` moving by ``disp [n, 2]``."""
    corners, disp = data
    return polygons_intersecting(corners[i], corners[j], disp[i], disp[j])


# ----------------------------------------------------------------------------- config and state
@dataclass(frozen=True)
class IntersectionConfig:
    """Parameters of the intersection world (highway-env's names where it has them)."""

    n_agents: int | tuple[int, int] = 4  # controlled vehicles
    n_max: int = 4
    policy_frequency: int = 1  # decisions per second
    simulation_frequency: int = 15  # substeps per second
    duration: float = 13.0  # seconds
    max_steps: int | None = None  # decisions; None: duration * policy_frequency
    destination: str = "o1"  # "o0".."o3", "left", "right", "straight" or "random"
    target_speeds: tuple[float, ...] = (0.0, 4.5, 9.0)
    collision_reward: float = -5.0
    high_speed_reward: float = 1.0
    arrived_reward: float = 1.0
    reward_speed_range: tuple[float, float] = (7.0, 9.0)
    normalize_reward: bool = False
    vehicles_count: int = 15  # observed rows, the agent included
    absolute: bool = True
    order: str = "sorted"  # or "shuffled"
    initial_vehicle_count: int = 0
    spawn_probability: float = 0.0
    challenger: bool | None = None  # None: with initial traffic
    max_others: int | None = None  # slots for other vehicles; None: enough for the traffic settings


@struct.dataclass
class IntersectionState:
    pos: Array  # [N, 2] m (slots: the n_max agents, then the other vehicles)
    heading: Array  # [N] rad, not wrapped
    speed: Array  # [N] m/s
    target_speed: Array  # [N] m/s
    route: Array  # [N, 3] int32 lane ids (incoming, turn, exit)
    seg: Array  # [N] int32 index in route of the lane followed
    present: Array  # [N] bool on the road (for the agents: active)
    crashed: Array  # [N] bool crashed during the current decision step
    impact: Array  # [N, 2] m pending collision push, applied on the next substep
    has_impact: Array  # [N] bool
    delta: Array  # [N] IDM exponent
    yielding: Array  # [N] bool
    born: Array  # [N] int32 creation rank (highway-env's order of road.vehicles: lower came first)
    births: Array  # [] int32 vehicles created so far
    perm: Array  # [n_max, vehicles_count - 1] int32 order of the observed rows
    road_steps: Array  # [] int32 substeps since the road was built (the regulation clock)
    t: Array  # [] int32 decisions taken
    crashes: Array  # [] int32 agents crashed so far this episode


def _fence(tree: Any) -> Any:
    """An optimization barrier: XLA compiles what comes before and after it apart, so the rounding of each substep
    and observation does not depend on the program around it (batched or not, with a reset or not)."""
    return jax.lax.optimization_barrier(tree)


def _select(pred: Array, a: Any, b: Any) -> Any:
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


class Intersection(Env):
    """highway-env's intersection: agents cross a four-way junction with a priority road (module docstring)."""

    name = "intersection"
    # the contract's small world has no traffic: with it, XLA may fuse (and contract the multiply-adds of) a batched
    # program differently from a single one, so vmapped and single runs agree to float rounding, not bit for bit
    small = {"n_agents": (1, 2), "n_max": 3, "policy_frequency": 5}
    obs_dtype = jnp.float32
    reset_share = 0.125  # a reset simulates 3 s of traffic: AutoReset resets only the envs that ended
    obs_channels = FEATURES
    pos_extent = 2 * X_RANGE

    def __init__(self, **overrides):
        cfg = build_config(IntersectionConfig, overrides, "intersection")
        check_int("n_max", cfg.n_max, 1)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        check_int("simulation_frequency", cfg.simulation_frequency, 1)
        check_int("policy_frequency", cfg.policy_frequency, 1)
        if cfg.simulation_frequency % cfg.policy_frequency:
            raise ValueError(f"policy_frequency={cfg.policy_frequency} must divide "
                             f"simulation_frequency={cfg.simulation_frequency}")
        check_number("duration", cfg.duration, 0.0)
        if cfg.max_steps is not None:
            check_int("max_steps", cfg.max_steps, 1)
        steps = cfg.max_steps or math.ceil(cfg.duration * cfg.policy_frequency - 1e-9)
        if steps < 1:
            raise ValueError(f"duration={cfg.duration} gives no decision at policy_frequency={cfg.policy_frequency}")
        if cfg.destination not in (*(f"o{c}" for c in range(4)), *TURNS, "random"):
            raise ValueError(f"destination must be one of o0..o3, {', '.join(TURNS)} or random, "
                             f"got {cfg.destination!r}")
        speeds = cfg.target_speeds
        if not isinstance(speeds, tuple | list) or len(speeds) < 2:
            raise ValueError(f"target_speeds must be at least two increasing numbers, got {speeds!r}")
        speeds = [check_number("target_speeds", v) for v in speeds]
        if any(b <= a for a, b in zip(speeds, speeds[1:], strict=False)):
            raise ValueError(f"target_speeds must be increasing, got {cfg.target_speeds!r}")
        lo, hi = (cfg.reward_speed_range if isinstance(cfg.reward_speed_range, tuple | list)
                  and len(cfg.reward_speed_range) == 2 else (None, None))
        if lo is None or check_number("reward_speed_range", lo) >= check_number("reward_speed_range", hi):
            raise ValueError(f"reward_speed_range must be (low, high) with low < high, got {cfg.reward_speed_range!r}")
        for f in ("collision_reward", "high_speed_reward", "arrived_reward"):
            check_number(f, getattr(cfg, f))
        if cfg.normalize_reward and cfg.collision_reward == cfg.arrived_reward:
            raise ValueError("normalize_reward needs collision_reward != arrived_reward")
        for f in ("normalize_reward", "absolute"):
            if not isinstance(getattr(cfg, f), bool):
                raise ValueError(f"{f} must be a bool, got {getattr(cfg, f)!r}")
        check_int("vehicles_count", cfg.vehicles_count, 1)
        if cfg.order not in ("sorted", "shuffled"):
            raise ValueError(f"order must be 'sorted' or 'shuffled', got {cfg.order!r}")
        check_int("initial_vehicle_count", cfg.initial_vehicle_count, 0)
        check_number("spawn_probability", cfg.spawn_probability, 0.0, 1.0)
        if cfg.challenger is not None and not isinstance(cfg.challenger, bool):
            raise ValueError(f"challenger must be a bool or None, got {cfg.challenger!r}")
        self.challenger = cfg.initial_vehicle_count > 0 if cfg.challenger is None else cfg.challenger
        if cfg.max_others is None:
            others = max(cfg.initial_vehicle_count - 1, 0) + self.challenger + (16 if cfg.spawn_probability > 0 else 0)
        else:
            others = check_int("max_others", cfg.max_others, 0)
        self.cfg = cfg
        self.n_max = cfg.n_max
        self.n_others = others
        self.n_vehicles = cfg.n_max + others
        self.frames = cfg.simulation_frequency // cfg.policy_frequency
        self.dt = 1 / cfg.simulation_frequency
        self.regulation_period = int(1 / self.dt / REGULATION_FREQUENCY)
        self.max_steps = steps
        self.num_actions = 3
        self.obs_shape = (cfg.vehicles_count, len(FEATURES))
        self.state_shape = (self.n_vehicles * len(FEATURES),)
        self._backgrounds: dict = {}

    def info_spec(self) -> dict:
        z = jnp.zeros((), jnp.int32)
        return {"arrived": z, "crashed": z, "success": z}

    # ----- the driving rules ----------------------------------------------------------
    def speed_index(self, speed: Array) -> Array:
        """highway-env's ``speed_to_index``: the nearest entry of the (evenly spaced) target speeds."""
        ts = self.cfg.target_speeds
        x = (speed - ts[0]) / (ts[-1] - ts[0])
        return jnp.clip(jnp.round(x * (len(ts) - 1)), 0, len(ts) - 1).astype(jnp.int32)

    def _controls(self, st: IntersectionState, lane: Array | None) -> tuple[Array, Array, Array]:
        """(followed-lane index, steering, acceleration) of every slot: the agents' lane and speed controllers,
        the other vehicles' lane controller and IDM (``lane``: the nearest lanes, needed with traffic)."""
        rows = jnp.arange(self.n_vehicles)
        followed = st.route[rows, st.seg]
        s, _ = lane_local(followed, st.pos)
        ahead = st.present & (s > _tab("length")[followed] - LENGTH / 2)
        seg = jnp.where(ahead, jnp.minimum(st.seg + 1, 2), st.seg)
        followed = st.route[rows, seg]
        s, r = lane_local(followed, st.pos)
        future = lane_heading(followed, s + st.speed * TAU_PURSUIT)
        heading_command = jnp.arcsin(jnp.clip(-KP_LATERAL * r / not_zero(st.speed), -1, 1))
        heading_ref = future + jnp.clip(heading_command, -jnp.pi / 4, jnp.pi / 4)
        rate = KP_HEADING * wrap_to_pi(heading_ref - st.heading)
        slip = jnp.arcsin(jnp.clip(LENGTH / 2 / not_zero(st.speed) * rate, -1, 1))
        steering = jnp.clip(jnp.arctan(2 * jnp.tan(slip)), -MAX_STEERING, MAX_STEERING)
        acceleration = KP_A * (st.target_speed - st.speed)
        if self.n_others:
            agent = rows < self.n_max
            acceleration = jnp.where(agent, acceleration, self._idm(st, lane, followed))
        return seg, steering, acceleration

    def _idm(self, st: IntersectionState, lane: Array, followed: Array) -> Array:
        """IDM acceleration of every slot (``IDMVehicle.act``): behind its leader on its nearest lane, and the lower
        of that and the one behind the leader on the lane it follows where the two differ."""
        acc = self._idm_behind(st, lane, lane)
        acc = jnp.where(lane != followed, jnp.minimum(acc, self._idm_behind(st, followed, lane)), acc)
        return jnp.clip(acc, -IDM_ACC_MAX, IDM_ACC_MAX)

    def _idm_behind(self, st: IntersectionState, search: Array, lane: Array) -> Array:
        """IDM's ``acceleration`` with the leader found on ``search`` (``road.neighbour_vehicles``: the nearest
        vehicle ahead within 1 m of that lane) and its distance measured along ``lane``."""
        n = self.n_vehicles
        s, lat = lane_local(search[:, None], st.pos[None, :, :])  # [i, j]: j on i's lane
        own = jnp.diagonal(s)
        length = _tab("length")[search][:, None]
        on_lane = (jnp.abs(lat) <= LANE_WIDTH / 2 + 1) & (s >= -LENGTH) & (s < length + LENGTH)
        ahead = on_lane & st.present[None, :] & ~jnp.eye(n, dtype=bool) & (s >= own[:, None])
        front = jnp.argmin(jnp.where(ahead, s, jnp.inf), axis=1)
        target = jnp.clip(st.target_speed, 0, SPEED_LIMIT)
        acc = IDM_COMFORT_ACC_MAX * (1 - jnp.power(jnp.maximum(st.speed, 0) / jnp.abs(not_zero(target)), st.delta))
        direction = jnp.stack([jnp.cos(st.heading), jnp.sin(st.heading)], -1)
        velocity = st.speed[:, None] * direction
        dv = ((velocity - velocity[front]) * direction).sum(-1)
        ab = -IDM_COMFORT_ACC_MAX * IDM_COMFORT_ACC_MIN
        gap = IDM_DISTANCE_WANTED + st.speed * IDM_TIME_WANTED + st.speed * dv / (2 * jnp.sqrt(ab))
        d = lane_local(lane, st.pos[front])[0] - lane_local(lane, st.pos)[0]
        return acc - jnp.where(ahead.any(1), IDM_COMFORT_ACC_MAX * jnp.power(gap / not_zero(d), 2), 0.0)

    def _regulate(self, st: IntersectionState, lane: Array) -> tuple[Array, Array]:
        """``RegulatedRoad.enforce_road_rules``: release the yielding vehicles, then make the other vehicle of each
        predicted conflict that has the lower priority (or is behind) yield; gives (target speeds, yielding)."""
        n = self.n_vehicles
        rows = jnp.arange(n)
        target = jnp.where(st.yielding, SPEED_LIMIT, st.target_speed)
        # constant-speed predictions along the rest of each route, from the position on the nearest lane
        s0, _ = lane_local(lane, st.pos)
        times = jnp.asarray(PREDICTION_TIMES)
        long = s0[:, None] + st.speed[:, None] * times[None, :]  # [n, T]
        seg = jnp.broadcast_to(st.seg[:, None], long.shape)
        for _ in range(2):
            on = st.route[rows[:, None], seg]
            onward = (seg < 2) & (long > _tab("length")[on])
            long = jnp.where(onward, long - _tab("length")[on], long)
            seg = jnp.where(onward, seg + 1, seg)
        on = st.route[rows[:, None], seg]
        p, h = lane_position(on, long), lane_heading(on, long)  # [n, T, 2], [n, T]
        apart = p[None] - p[:, None]
        near = _dot(apart, apart) <= LENGTH**2  # [i, j, T]
        pair = (rows[:, None] < rows[None, :]) & st.present[:, None] & st.present[None, :]
        conflict = on_pairs(pair & near.any(-1), _meet, (near, p, h), MEETING_PAIRS)
        priority = _tab("priority")[lane]
        direction = jnp.stack([jnp.cos(st.heading), jnp.sin(st.heading)], -1)
        gap = st.pos[None, :, :] - st.pos[:, None, :]  # [i, j]: j - i
        ahead = (direction[:, None, :] * gap).sum(-1)  # i.front_distance_to(j)
        # respect_priorities(v1, v2) with v1 the earlier in the list: v1 yields if lower priority or more behind;
        # head-on (equal within TIE_DISTANCE) v2 yields, as in highway-env's exact ties
        first = st.born[:, None] < st.born[None, :]
        behind = jnp.where(jnp.abs(ahead - ahead.T) <= TIE_DISTANCE, ~first, ahead > ahead.T)
        i_yields = (priority[:, None] < priority[None, :]) | ((priority[:, None] == priority[None, :]) & behind)
        yields = (conflict & i_yields).any(1) | (conflict & ~i_yields).any(0)
        yields = yields & (rows >= self.n_max)  # agents (highway-env's MDPVehicle) never yield
        return jnp.where(yields, 0.0, target), yields

    def _substep(self, st: IntersectionState) -> IntersectionState:
        """One simulation step of ``dt``: act, regulate (every 7th), move, collide."""
        lane = closest_lane(st.pos, st.heading) if self.n_others else None
        seg, steering, acceleration = self._controls(st, lane)
        st = st.replace(seg=seg, road_steps=st.road_steps + 1)
        if self.n_others:
            now = st.road_steps % self.regulation_period == 0  # a seventh of the substeps: computed only then
            target, yielding = when_some(now, self._regulate, (st.target_speed, st.yielding), st, lane, share=0.25)
            st = st.replace(target_speed=target, yielding=yielding)
        # Vehicle.step (clip_actions first)
        steering = jnp.where(st.crashed, 0.0, steering)
        acceleration = jnp.where(st.crashed, -st.speed, acceleration)
        acceleration = jnp.where(st.speed > MAX_SPEED, jnp.minimum(acceleration, MAX_SPEED - st.speed),
                                 jnp.where(st.speed < -MAX_SPEED, jnp.maximum(acceleration, -MAX_SPEED - st.speed),
                                           acceleration))
        beta = jnp.arctan(1 / 2 * jnp.tan(steering))
        move = st.speed[:, None] * jnp.stack([jnp.cos(st.heading + beta), jnp.sin(st.heading + beta)], -1) * self.dt
        pos = st.pos + move + jnp.where(st.has_impact[:, None], st.impact, 0.0)
        crashed = st.crashed | st.has_impact
        heading = st.heading + st.speed * jnp.sin(beta) / (LENGTH / 2) * self.dt
        speed = st.speed + acceleration * self.dt
        p = st.present
        st = st.replace(pos=jnp.where(p[:, None], pos, st.pos), heading=jnp.where(p, heading, st.heading),
                        speed=jnp.where(p, speed, st.speed), crashed=crashed & p)
        return self._collide(st)

    def _collide(self, st: IntersectionState) -> IntersectionState:
        """``Road.step``'s collision pass over the pairs in list (creation) order: crash the overlapping, push the
        about-to-overlap."""
        n = self.n_vehicles
        rows = jnp.arange(n)
        first = st.born[:, None] < st.born[None, :]  # [i, j]: i handles the pair (i, j)
        direction = jnp.stack([jnp.cos(st.heading), jnp.sin(st.heading)], -1)
        disp = st.speed[:, None] * direction * self.dt
        dist = jnp.linalg.norm(st.pos[None, :] - st.pos[:, None], axis=-1)
        close = dist <= DIAGONAL + st.speed[:, None] * self.dt  # the spherical pre-check, with the first one's speed
        pair = first & st.present[:, None] & st.present[None, :] & close
        hit, will, push = on_pairs(pair, _sat, (box_corners(st.pos, st.heading), disp), CLOSE_PAIRS)
        crashed = st.crashed | hit.any(1) | hit.any(0)
        # each vehicle keeps the push of the last pair (in loop order) that will intersect it
        key = jnp.where(st.present, st.born, jnp.iinfo(jnp.int32).max)
        before = (key[None, :] < key[:, None]) | ((key[None, :] == key[:, None]) & (rows[None, :] < rows[:, None]))
        rank = before.sum(1)  # the list position (a stable sort's rank, counted: sorting is slow on CPU)
        order = jnp.where(will, rank[:, None] * n + rank[None, :], -1)
        order = jnp.maximum(order, order.T)  # [i, j]: the loop position of the pair {i, j}
        other = jnp.argmax(order, axis=1)
        has_impact = order.max(1) >= 0
        impact = jnp.where(first[rows, other][:, None], push[rows, other] / 2, -push[other, rows] / 2)
        return st.replace(crashed=crashed, impact=jnp.where(has_impact[:, None], impact, 0.0), has_impact=has_impact)

    def _spawn(self, key: Array, st: IntersectionState, longitudinal: float, position_deviation: float,
               speed_deviation: float, probability: float, go_straight: bool = False) -> IntersectionState:
        """``_spawn_vehicle``: maybe add an IDM vehicle on a random approach (into the first free other slot)."""
        ks = jax.random.split(key, 6)
        origin = jax.random.randint(ks[1], (), 0, 4)
        goal = (origin + 2) % 4 if go_straight else (origin + jax.random.randint(ks[2], (), 1, 4)) % 4
        s = longitudinal + 5 + jax.random.normal(ks[3]) * position_deviation
        speed = 8 + jax.random.normal(ks[4]) * speed_deviation
        lane = 5 * origin
        pos = lane_position(lane, s)
        free = ~st.present[self.n_max:]
        slot = self.n_max + jnp.argmax(free)
        clear = ~(st.present & (jnp.linalg.norm(st.pos - pos, axis=-1) < 15)).any()
        ok = (jax.random.uniform(ks[0]) <= probability) & clear & free.any()
        delta = jax.random.uniform(ks[5], (), minval=IDM_DELTA_RANGE[0], maxval=IDM_DELTA_RANGE[1])

        def put(x, v):
            return x.at[slot].set(jnp.where(ok, v, x[slot]))

        return st.replace(pos=put(st.pos, pos), heading=put(st.heading, lane_heading(lane, s)),
                          speed=put(st.speed, speed), target_speed=put(st.target_speed, speed),
                          route=put(st.route, jnp.asarray(ROUTE_BY_GOAL)[origin, goal]), seg=put(st.seg, 0),
                          present=put(st.present, True), crashed=put(st.crashed, False),
                          has_impact=put(st.has_impact, False), delta=put(st.delta, delta),
                          yielding=put(st.yielding, False), born=put(st.born, st.births),
                          births=st.births + ok.astype(jnp.int32))

    def _remove(self, st: IntersectionState, gone: Array) -> IntersectionState:
        keep = st.present & ~gone
        return st.replace(present=keep, crashed=st.crashed & keep, has_impact=st.has_impact & keep,
                          yielding=st.yielding & keep)

    def _clear_and_spawn(self, key: Array, st: IntersectionState) -> IntersectionState:
        """``step``'s tail: other vehicles 80 m along an exit lane leave, then maybe one spawns."""
        lane = closest_lane(st.pos, st.heading)
        s, _ = lane_local(lane, st.pos)
        leaving = (jnp.arange(self.n_vehicles) >= self.n_max) & _tab("exit")[lane] & \
            (s >= _tab("length")[lane] - 4 * LENGTH)
        st = self._remove(st, leaving)
        return self._spawn(key, st, 0.0, 1.0, 1.0, self.cfg.spawn_probability)

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> IntersectionState:
        cfg, n, nv = self.cfg, self.n_max, self.n_vehicles
        k_n, k_s, k_goal, k_traffic, k_challenger, k_perm = jax.random.split(key, 6)
        f = jnp.zeros(nv)
        st = IntersectionState(
            pos=jnp.zeros((nv, 2)), heading=f, speed=f, target_speed=f, route=jnp.zeros((nv, 3), jnp.int32),
            seg=jnp.zeros(nv, jnp.int32), present=jnp.zeros(nv, bool), crashed=jnp.zeros(nv, bool),
            impact=jnp.zeros((nv, 2)), has_impact=jnp.zeros(nv, bool), delta=jnp.full(nv, 4.0),
            yielding=jnp.zeros(nv, bool), born=jnp.zeros(nv, jnp.int32), births=jnp.zeros((), jnp.int32),
            perm=self._perm(k_perm), road_steps=jnp.zeros((), jnp.int32),
            t=jnp.zeros((), jnp.int32), crashes=jnp.zeros((), jnp.int32))
        if self.n_others and cfg.initial_vehicle_count > 1:
            longs = np.linspace(0, 80, cfg.initial_vehicle_count)[:-1]

            def candidate(s, x):
                return self._spawn(x[0], s, x[1], 1.0, 1.0, INITIAL_SPAWN_PROBABILITY), None

            st, _ = jax.lax.scan(candidate, st, (jax.random.split(k_traffic, len(longs)), jnp.asarray(longs)))
            st = jax.lax.fori_loop(0, WARMUP_SECONDS * cfg.simulation_frequency,
                                   lambda _, s: _fence(self._substep(_fence(s))), _fence(st))
            st = self._remove(st, st.crashed)
        if self.n_others and self.challenger:
            st = self._spawn(k_challenger, st, 60.0, 0.1, 0.0, 1.0, go_straight=True)
        st = st.replace(road_steps=jnp.asarray(WARMUP_SECONDS * cfg.simulation_frequency, jnp.int32))
        # the agents
        count = draw_count(k_n, *self.agent_range)
        active = jnp.arange(n) < count
        origin = jnp.arange(n) % 4
        k_s, k_turn = jax.random.split(k_s)
        s0 = 60 + 5 * (1 + jax.random.normal(k_s, (n,)))
        incoming = 5 * origin
        if cfg.destination in TURNS:
            route = jnp.asarray(ROUTE_BY_TURN)[origin, TURNS.index(cfg.destination)]
        else:
            goal = (jax.random.randint(k_goal, (n,), 1, 4) if cfg.destination == "random"
                    else jnp.full(n, int(cfg.destination[1:])))
            route = jnp.asarray(ROUTE_BY_GOAL)[origin, goal]
        pos = lane_position(incoming, s0)
        target = jnp.asarray(cfg.target_speeds)[self.speed_index(jnp.full(n, SPEED_LIMIT))]

        def agents(x, v):
            v = jnp.where(active.reshape(-1, *[1] * (v.ndim - 1)), v, jnp.zeros_like(v))
            return x.at[:n].set(v.astype(x.dtype))

        st = st.replace(pos=agents(st.pos, pos), heading=agents(st.heading, lane_heading(incoming, 60.0)),
                        speed=agents(st.speed, jnp.full(n, SPEED_LIMIT)), target_speed=agents(st.target_speed, target),
                        route=agents(st.route, route), seg=agents(st.seg, jnp.zeros(n, jnp.int32)),
                        present=agents(st.present, active), born=st.born.at[:n].set(st.births + jnp.arange(n)),
                        births=st.births + n)
        if self.n_others:  # other vehicles within 20 m of an agent are removed
            near = jnp.linalg.norm(st.pos[n:, None] - pos[None], axis=-1) < 20
            st = self._remove(st, jnp.concatenate([jnp.zeros(n, bool), (near & active[None]).any(1)]))
        return _fence(st)

    def _perm(self, key: Array) -> Array:
        m = self.cfg.vehicles_count - 1
        if self.cfg.order == "sorted":
            return jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (self.n_max, m))
        return jax.vmap(lambda k: jax.random.permutation(k, m))(jax.random.split(key, self.n_max)).astype(jnp.int32)

    def transition(self, key: Array, state: IntersectionState, actions: Array) -> tuple[IntersectionState, Step]:
        cfg, n = self.cfg, self.n_max
        k_spawn, k_perm = jax.random.split(key)
        st = state
        if self.n_others:  # after the previous decision's observation, as highway-env's step ends
            st = _select(st.t > 0, self._clear_and_spawn(k_spawn, st), st)
        active = st.present[:n]
        a = jnp.asarray(actions, jnp.int32)
        change = active & ((a == FASTER) | (a == SLOWER))
        index = jnp.clip(self.speed_index(st.speed[:n]) + (a == FASTER) - (a == SLOWER), 0, len(cfg.target_speeds) - 1)
        target = jnp.where(change, jnp.asarray(cfg.target_speeds)[index], st.target_speed[:n])
        st = st.replace(target_speed=st.target_speed.at[:n].set(target.astype(st.target_speed.dtype)))
        st = jax.lax.fori_loop(0, self.frames, lambda _, s: _fence(self._substep(_fence(s))), _fence(st))
        # rewards on the state after the decision (highway-env's _agent_reward)
        pos, speed = st.pos[:n], st.speed[:n]
        lane = closest_lane(pos, st.heading[:n])
        s, r = lane_local(lane, pos)
        arrived = _tab("exit")[lane] & (s >= EXIT_DISTANCE)
        on_road = (jnp.abs(r) <= LANE_WIDTH / 2) & (s >= -LENGTH) & (s < _tab("length")[lane] + LENGTH)
        crashed = st.crashed[:n]
        lo, hi = cfg.reward_speed_range
        fast = jnp.clip((speed - lo) * (1 / (hi - lo)), 0, 1)
        reward = cfg.collision_reward * crashed + cfg.high_speed_reward * fast + cfg.arrived_reward * arrived
        reward = jnp.where(arrived, cfg.arrived_reward, reward) * on_road
        if cfg.normalize_reward:
            reward = (reward - cfg.collision_reward) * (1 / (cfg.arrived_reward - cfg.collision_reward))
        reward = jnp.where(active, reward, 0.0).astype(jnp.float32)
        leave = active & (crashed | arrived)
        st = self._remove(st, jnp.concatenate([leave, st.crashed[n:]]))
        t = st.t + 1
        crashes = st.crashes + (active & crashed).sum().astype(jnp.int32)
        st = st.replace(t=t, crashes=crashes, perm=self._perm(k_perm) if cfg.order == "shuffled" else st.perm)
        terminated = ~st.present[:n].any()
        truncated = (t >= self.max_steps) & ~terminated
        info = {"arrived": (active & arrived).sum().astype(jnp.int32),
                "crashed": (active & crashed).sum().astype(jnp.int32),
                # 1 on the last step of an episode no agent crashed in: its episode mean is Table 4's success rate
                "success": ((terminated | truncated) & (crashes == 0)).astype(jnp.int32)}
        return st, Step(reward=reward, terminated=terminated, truncated=truncated, info=info)

    # ----- what the agents see -------------------------------------------------------
    def features(self, st: IntersectionState) -> Array:
        """Raw ``(presence, x, y, vx, vy, cos h, sin h)`` of every slot ``[N, 7]`` (zero when absent)."""
        c, s = jnp.cos(st.heading), jnp.sin(st.heading)
        f = jnp.stack([jnp.ones_like(c), st.pos[:, 0], st.pos[:, 1], st.speed * c, st.speed * s, c, s], -1)
        return jnp.where(st.present[:, None], f, 0.0)

    @staticmethod
    def scale(f: Array) -> Array:
        """KinematicObservation's normalize_obs: x, y from [-100, 100], vx, vy from [-20, 20] to [-1, 1], clipped."""
        # lmap(v, [-a, a], [-1, 1]) = v * (1 / a): a single multiplication, which XLA computes alike in batched and
        # single programs (it may fuse a multiply-add, or turn a division by a constant, differently in each)
        inv = jnp.asarray([1.0, 1 / X_RANGE, 1 / X_RANGE, 1 / V_RANGE, 1 / V_RANGE, 1.0, 1.0])
        return jnp.where(inv < 1, jnp.clip(f * inv, -1, 1), f)

    def observe(self, state: IntersectionState) -> View:
        cfg, n, nv = self.cfg, self.n_max, self.n_vehicles
        state = _fence(state)
        active = state.present[:n]
        raw = self.features(state)
        pos = state.pos[:n]
        lane = closest_lane(pos, state.heading[:n])
        s, _ = lane_local(lane[:, None], state.pos[None])  # [i, j]: j along i's nearest lane
        along = s - jnp.diagonal(s[:, :n])[:, None]
        dist = jnp.linalg.norm(state.pos[None] - pos[:, None], axis=-1)
        seen = state.present[None] & ~jnp.eye(n, nv, dtype=bool) & (dist < PERCEPTION_DISTANCE) & \
            (along > -2 * LENGTH)
        m = min(cfg.vehicles_count - 1, nv)
        order = jnp.argsort(jnp.where(seen, jnp.abs(along), jnp.inf), axis=1, stable=True)[:, :m]
        rows = raw[order]  # [n, m, 7]
        if not cfg.absolute:
            rows = rows.at[..., 1:5].add(-raw[:n, None, 1:5])
        rows = jnp.where(jnp.take_along_axis(seen, order, 1)[..., None], self.scale(rows), 0.0)
        rows = jnp.pad(rows, ((0, 0), (0, cfg.vehicles_count - 1 - m), (0, 0)))
        rows = jnp.take_along_axis(rows, state.perm[..., None], 1)
        obs = jnp.concatenate([self.scale(raw[:n])[:, None], rows], 1)
        obs = jnp.where(active[:, None, None], obs, 0.0).astype(jnp.float32)
        mask = jnp.where(active[:, None], True, jnp.arange(3)[None] == IDLE)
        glob = jnp.where(state.present[:, None], self.scale(raw), 0.0).reshape(-1).astype(jnp.float32)
        where = jnp.where(active[:, None], jnp.clip((pos + X_RANGE) * (1 / (2 * X_RANGE)), 0, 1), 0.0)
        where = where.astype(jnp.float32)
        return View(obs=obs, active=active, action_mask=mask, state=glob, pos=where)

    # ----- pictures ------------------------------------------------------------------
    AGENT_COLOURS = ((214, 48, 39), (46, 160, 67), (240, 140, 20), (142, 68, 173), (22, 160, 160),
                     (200, 60, 150), (140, 100, 50), (230, 200, 30))
    OTHER_COLOUR = (60, 110, 210)
    ROAD, GROUND = (110, 110, 110), (196, 214, 180)

    def _background(self, scale: float, extent: float) -> np.ndarray:
        key = (scale, extent)
        if key not in self._backgrounds:
            size = int(round(2 * extent * scale))
            c = -extent + (np.arange(size) + 0.5) / scale
            x, y = np.meshgrid(c, c)  # rows: y (south down), columns: x
            p = np.stack([x, y], -1)
            road = np.zeros((size, size), bool)
            lz = LANES
            for i in range(len(lz.length)):
                if lz.arc[i]:
                    d = p - lz.center[i]
                    phi = lz.phase[i] + ((np.arctan2(d[..., 1], d[..., 0]) - lz.phase[i] + np.pi) % (2 * np.pi) - np.pi)
                    s = lz.turn[i] * (phi - lz.phase[i]) * lz.radius[i]
                    r = lz.turn[i] * (lz.radius[i] - np.linalg.norm(d, axis=-1))
                else:
                    d = p - lz.start[i]
                    s = d @ lz.direction[i]
                    r = d @ np.array([-lz.direction[i][1], lz.direction[i][0]])
                road |= (np.abs(r) <= LANE_WIDTH / 2) & (s >= 0) & (s <= lz.length[i])
            img = np.empty((size, size, 3), np.uint8)
            img[...] = self.GROUND
            img[road] = self.ROAD
            self._backgrounds[key] = img
        return self._backgrounds[key]

    def draw(self, state: IntersectionState, scale: float = 3.0, extent: float = 64.0) -> np.ndarray:
        """RGB ``uint8 [H, W, 3]`` picture of ``state`` (``2 * extent`` metres square around the centre at ``scale``
        pixels per metre, south down): roads grey, vehicles filled rotated rectangles, agents in their own colours,
        other vehicles blue; vehicles that left are not drawn."""
        st = jax.tree.map(np.asarray, state)
        if st.pos.shape != (self.n_vehicles, 2):
            raise ValueError(f"pos of shape {st.pos.shape} does not match {(self.n_vehicles, 2)} (batched state?)")
        img = self._background(scale, extent).copy()
        size = img.shape[0]
        c = -extent + (np.arange(size) + 0.5) / scale
        for i in np.flatnonzero(st.present):
            colour = np.asarray(self.AGENT_COLOURS[i % len(self.AGENT_COLOURS)] if i < self.n_max
                                else self.OTHER_COLOUR, np.uint8)
            x, y = st.pos[i]
            reach = DIAGONAL / 2
            cols = np.flatnonzero(np.abs(c - x) <= reach)
            rows = np.flatnonzero(np.abs(c - y) <= reach)
            if not len(cols) or not len(rows):
                continue
            px, py = np.meshgrid(c[cols], c[rows])
            ch, sh = np.cos(st.heading[i]), np.sin(st.heading[i])
            u = (px - x) * ch + (py - y) * sh
            v = -(px - x) * sh + (py - y) * ch
            inside = (np.abs(u) <= LENGTH / 2) & (np.abs(v) <= WIDTH / 2)
            edge = inside & ((np.abs(u) > LENGTH / 2 - 1 / scale) | (np.abs(v) > WIDTH / 2 - 1 / scale))
            block = img[rows[0]: rows[-1] + 1, cols[0]: cols[-1] + 1]
            block[inside] = colour
            block[edge] = (colour * 0.55).astype(np.uint8)
        return img

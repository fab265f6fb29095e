"""The takeout-delivery platform (Sec. 3 of the takeout paper): agents pick orders up at restaurants and deliver them.

A 20 x 20 board (the interior of a walled ``map_size`` = 22 map, as in every grid world) holds
``n_agents`` (12) delivery agents and 10 restaurants at fixed cells (``restaurants``; cell kind
``"restaurant"``, floor; by default :data:`RESTAURANTS`, scaled to a smaller board). Up to
``capacity`` (5) agents may stand on one cell: the engine's
multi-occupancy option (``Grid(capacity=...)``), under which moves are simultaneous, a move into
a full cell fails and the lowest slots win a contested one. Actions: up, right, down, left (0-3,
the paper's order; there is no "stay"). Agents start on random cells each episode.

Orders. ``n_orders`` (344) orders per episode, each from a uniformly random restaurant at a
uniformly random step of the first ``order_window`` steps (default ``max_steps - max_steps // 15``,
672 of 720: the last two 25-step deliveries' worth of steps bring no new orders, so that every order
can be completed, as the paper's 100% rates imply), drawn at reset. An order waits at its
restaurant until contracted; orders have no time limit. Per step:

1. **Moves.** A *guided* agent (contracted, not yet at its restaurant) is navigated: its move is
   the guide's, one step along x, then along y, towards the restaurant (its action mask allows only
   that move, and the world plays that move whatever the action). The others move as they choose.
   Bumping the border (a move into the wall) costs ``border_reward`` (-0.1).
2. **Delivery.** A carrier on its customer's cell delivers (``delivery_reward``, +10) and is free.
3. **Arrivals** of this step's orders at their restaurants.
4. **Contracts** (the paper's "particular rule", as its Fig. 1 example): each restaurant with a
   waiting order, in index order, contracts its oldest one to the nearest free agent (Manhattan
   distance; the lowest slot on a tie) inside its ``broadcast`` x ``broadcast`` (5 x 5) area around
   it; one contract per restaurant per step. A busy agent (guided or carrying) is never contracted.
5. **Pickup.** A guided agent on its restaurant's cell picks the order up (``pickup_reward``, +5):
   its customer appears at a uniformly random board cell other than the restaurant's, seen only by
   this agent, which must find it (it is free to move from the next step).

Every active agent pays ``step_reward`` (-0.01) on every step. Episodes end by truncation only,
after ``max_steps`` (720).

Observation (the paper's Input1 and Input2 as one ``uint8 [2V+1, 2V+1, 11]`` stack, ``obs_scale``
1/255): the square window of radius ``view`` (V = 6, 7 or 9) around the agent with channels
``wall`` (the border and beyond), ``agents`` (agents on the cell x 51: 255 at five), ``restaurant``,
``orders`` (waiting orders at the restaurant x 51, at most five counted), ``customer`` (this agent's
customer, while it carries); then constant planes: ``target_right``, ``target_left``,
``target_down``, ``target_up`` (the distance to the agent's target, its restaurant while guided and
its customer while carrying, along each direction over ``map_size - 3``; 0 when free) and
``guided``, ``carrying`` (255 in that phase). Global state (``View.state``): per slot ``(x, y,
active)`` over ``map_size - 1``, then per slot its phase over 2, then the waiting orders per
restaurant over 5.

Metrics (``info``, per step): ``ordered``, ``delivered``, ``picked`` (counts), ``completion``
(100 / the episode's orders per delivery: its episode sum is the % of the episode's orders
delivered), ``completion_r1`` ... ``completion_rK`` (the same per restaurant, over that
restaurant's orders: Table 2), ``completion_mean`` (their mean: Table 2's "average"),
``order_steps`` (the steps from arrival to delivery, summed over
the step's deliveries) and ``locations`` (``int32 [20, 20]``: active agents per board cell after the
step's moves, the heat maps of Fig. 6).

Choices where the paper is silent (all configurable): the restaurants' cells (the paper gives them
only in its figures: r1 and r4 near corners, r5 and r8 central, two near the bottom-right corner);
the arrival process (uniform over restaurants and over the order window); "nearest free agent" (an
inference from Fig. 1); one contract per restaurant per step; the customer drawn at pickup; the
guide's path; a move into a full cell is not a border bump. The optimal return is not known.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Step, View, agent_range, build_config, check_int, draw_count
from envs_jax.grid import Bodies, BodyType
from envs_jax.teams import GridAgentsEnv

# the world's actions (up, right, down, left) as the engine's speed-1 moves (up, left, stay, right, down)
MOVES = (0, 3, 4, 1)
DELTAS = np.asarray([(0, -1), (1, 0), (0, 1), (-1, 0)], np.int32)  # (dx, dy) per world action
FREE, GUIDED, CARRYING = 0, 1, 2
# (x, y) on the 22 x 22 map (the board is 1..20): r1 and r4 near corners, r5 and r8 central, r9 and r10 near the
# bottom-right corner (the paper's Fig. 6 places them; it gives no coordinates)
RESTAURANTS = ((2, 2), (10, 3), (17, 4), (2, 19), (8, 10), (16, 9), (5, 15), (12, 11), (19, 17), (16, 19))
CHANNELS = ("wall", "agents", "restaurant", "orders", "customer", "target_right", "target_left", "target_down",
            "target_up", "guided", "carrying")


def scaled_layout(map_size: int) -> tuple[tuple[int, int], ...]:
    """:data:`RESTAURANTS` (the 20 x 20 board's) scaled to the board of a ``map_size`` map."""
    b = map_size - 2
    return tuple((round((x - 1) * (b - 1) / 19) + 1, round((y - 1) * (b - 1) / 19) + 1) for x, y in RESTAURANTS)


@dataclass(frozen=True)
class TakeoutConfig:
    """Parameters of the takeout platform; the defaults are the paper's where it gives them (its Table 1)."""

    map_size: int = 22  # with the wall border: a 20 x 20 board
    n_agents: int | tuple[int, int] = 12
    n_max: int = 12
    capacity: int = 5  # agents per cell
    restaurants: tuple[tuple[int, int], ...] | None = None  # (x, y) map cells; None: RESTAURANTS, scaled to the board
    broadcast: int = 5  # M: the side of a restaurant's broadcast area (odd)
    n_orders: int = 344  # per episode
    order_window: int | None = None  # orders arrive over the first steps; None: max_steps - max_steps // 15
    view: int = 6  # V: the window is (2V + 1)^2
    max_steps: int = 720
    step_reward: float = -0.01
    border_reward: float = -0.1
    pickup_reward: float = 5.0
    delivery_reward: float = 10.0


@struct.dataclass
class TakeoutState:
    bodies: Bodies  # the agents; ``bodies.kinds`` marks the restaurants
    phase: Array  # [n_max] int32: FREE, GUIDED or CARRYING
    job: Array  # [n_max] int32: the order an agent is busy with, -1 when free
    customer: Array  # [n_max, 2] int32: the carrier's customer cell
    arrival: Array  # [n_orders] int32: the step each order arrives (sorted)
    source: Array  # [n_orders] int32: each order's restaurant
    status: Array  # [n_orders] int32: 0 not yet, 1 waiting, 2 contracted or carried, 3 delivered
    per_restaurant: Array  # [K] int32: this episode's orders per restaurant
    n_agents: Array  # [] int32
    t: Array  # [] int32


class Takeout(GridAgentsEnv):
    """The takeout platform: free agents wait for contracts, are guided to the restaurant, then find the customer."""

    name = "takeout"
    small = {"map_size": 10, "n_agents": (3, 4), "n_max": 5, "view": 2, "n_orders": 20, "max_steps": 40,
             "restaurants": ((2, 2), (6, 3), (3, 7))}
    ends_early = False

    def __init__(self, **overrides):
        cfg = build_config(TakeoutConfig, overrides, self.name)
        for f, lo in (("map_size", 5), ("n_max", 1), ("max_steps", 1), ("capacity", 1), ("view", 1),
                      ("broadcast", 1), ("n_orders", 1)):
            check_int(f, getattr(cfg, f), lo)
        if cfg.broadcast % 2 == 0:
            raise ValueError(f"broadcast (the area's side M) must be odd, got {cfg.broadcast}")
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        self.window = cfg.max_steps - cfg.max_steps // 15 if cfg.order_window is None else cfg.order_window
        check_int("order_window", self.window, 1)
        if self.window > cfg.max_steps:
            raise ValueError(f"order_window={self.window} exceeds max_steps={cfg.max_steps}")
        rest = np.asarray(scaled_layout(cfg.map_size) if cfg.restaurants is None else cfg.restaurants,
                          np.int32).reshape(-1, 2)
        if cfg.restaurants is not None and (len(rest) == 0 or len(rest) != len(cfg.restaurants)):
            raise ValueError(f"restaurants must be a non-empty tuple of (x, y) cells, got {cfg.restaurants!r}")
        if ((rest < 1) | (rest > cfg.map_size - 2)).any() or len({tuple(r) for r in rest.tolist()}) != len(rest):
            raise ValueError(f"restaurants must be distinct cells on the board (1..{cfg.map_size - 2}), got "
                             f"{tuple(map(tuple, rest.tolist()))!r}" + (" (the paper's layout scaled to this board: "
                                                                    "give restaurants)" if cfg.restaurants is None
                                                                    else ""))
        self.restaurants = rest
        self.set_grid(cfg, BodyType("agent", view_range=1.0, speed=1.0), state_extra=cfg.n_max + len(rest),
                      kinds=("restaurant",), capacity=cfg.capacity)
        self.num_actions = len(MOVES)
        self.noop = 0  # inactive slots have no body: any action does nothing
        self.obs_channels = CHANNELS
        self.obs_shape = (2 * cfg.view + 1, 2 * cfg.view + 1, len(CHANNELS))
        self.metric_names = ("ordered", "delivered", "picked", "completion", "completion_mean",
                             *(f"completion_r{k + 1}" for k in range(len(rest))), "order_steps")

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> TakeoutState:
        k_n, k_spawn, k_time, k_src = jax.random.split(key, 4)
        g, cfg = self.grid, self.cfg
        n = draw_count(k_n, *self.agent_range)
        m, pos, placed = g.place(k_spawn, jnp.asarray(g.base_map()), jnp.arange(g.n) < n)
        kinds = g.mark(jnp.asarray(g.base_kinds()), jnp.asarray(self.restaurants), "restaurant")
        bodies = Bodies(map=m, pos=pos, hp=jnp.ones(g.n, jnp.float32), alive=placed, kinds=kinds)
        arrival = jnp.sort(jax.random.randint(k_time, (cfg.n_orders,), 0, self.window, dtype=jnp.int32))
        source = jax.random.randint(k_src, (cfg.n_orders,), 0, len(self.restaurants), dtype=jnp.int32)
        per = jnp.zeros(len(self.restaurants), jnp.int32).at[source].add(1)
        return TakeoutState(bodies=bodies, phase=jnp.zeros(g.n, jnp.int32), job=jnp.full(g.n, -1, jnp.int32),
                            customer=jnp.zeros((g.n, 2), jnp.int32), arrival=arrival, source=source,
                            status=jnp.zeros(cfg.n_orders, jnp.int32), per_restaurant=per, n_agents=n,
                            t=jnp.zeros((), jnp.int32))

    def guide(self, state: TakeoutState) -> Array:
        """``int32 [n_max]``: each agent's guided action (along x first, then y, towards its job's restaurant)."""
        target = jnp.asarray(self.restaurants)[state.source[jnp.maximum(state.job, 0)]]
        d = target - state.bodies.pos
        return jnp.where(d[:, 0] > 0, 1, jnp.where(d[:, 0] < 0, 3, jnp.where(d[:, 1] > 0, 2, 0))).astype(jnp.int32)

    def transition(self, key: Array, state: TakeoutState, actions: Array) -> tuple[TakeoutState, Step]:
        cfg, g = self.cfg, self.grid
        alive = state.bodies.alive
        rest = jnp.asarray(self.restaurants)
        guided = alive & (state.phase == GUIDED)
        act = jnp.where(guided, self.guide(state), jnp.clip(actions.astype(jnp.int32), 0, len(MOVES) - 1))
        dest = state.bodies.pos + jnp.asarray(DELTAS)[act]
        bump = alive & (state.bodies.map[g.flat(dest)] == g.wall)
        bodies, _ = g.step(state.bodies, jnp.asarray(MOVES)[act])
        pos, t = bodies.pos, state.t
        # deliveries
        job = jnp.maximum(state.job, 0)
        delivered = alive & (state.phase == CARRYING) & (pos == state.customer).all(-1)
        order_done = jnp.zeros(cfg.n_orders + 1, bool).at[jnp.where(delivered, job, cfg.n_orders)].set(True)[:-1]
        status = jnp.where(order_done, 3, jnp.where((state.status == 0) & (state.arrival <= t), 1, state.status))
        phase = jnp.where(delivered, FREE, state.phase)
        jobs = jnp.where(delivered, -1, state.job)
        # contracts: each restaurant in turn, its oldest waiting order to the nearest free agent in its area
        half = cfg.broadcast // 2
        slot = jnp.arange(g.n)
        for k in range(len(self.restaurants)):
            waiting = (status == 1) & (state.source == k)
            order = jnp.argmax(waiting)
            free = alive & (phase == FREE) & (jnp.abs(pos - rest[k]) <= half).all(-1)
            dist = jnp.where(free, jnp.abs(pos - rest[k]).sum(-1) * g.n + slot, jnp.iinfo(jnp.int32).max)
            agent = jnp.argmin(dist)
            take = waiting.any() & free.any() & (slot == agent)
            phase = jnp.where(take, GUIDED, phase)
            jobs = jnp.where(take, order, jobs)
            status = status.at[order].set(jnp.where(take.any(), 2, status[order]))
        # pickups: a guided agent on its restaurant's cell
        src = state.source[jnp.maximum(jobs, 0)]
        picked = alive & (phase == GUIDED) & (pos == rest[src]).all(-1)
        customer = self.draw_customers(key, src)
        customer = jnp.where(picked[:, None], customer, state.customer)
        phase = jnp.where(picked, CARRYING, phase)
        reward = (cfg.step_reward + cfg.border_reward * bump + cfg.pickup_reward * picked
                  + cfg.delivery_reward * delivered)
        reward = jnp.where(alive, reward, 0.0).astype(jnp.float32)
        info = {**self.metrics(state, delivered, picked), "locations": self.occupancy(bodies)[1:-1, 1:-1]}
        new = state.replace(bodies=bodies, phase=phase, job=jobs, customer=customer, status=status, t=t + 1)
        return new, Step(reward=reward, terminated=jnp.zeros((), bool), truncated=t + 1 >= cfg.max_steps, info=info)

    def draw_customers(self, key: Array, source: Array) -> Array:
        """``int32 [n_max, 2]``: a uniformly random board cell per agent other than its restaurant ``source``'s."""
        inner = self.cfg.map_size - 2
        idx = jax.random.randint(key, (self.grid.n,), 0, inner * inner - 1)
        at = jnp.asarray(self.restaurants)[source] - 1
        idx = idx + (idx >= at[:, 1] * inner + at[:, 0])  # skip the restaurant's cell
        return jnp.stack([idx % inner, idx // inner], -1).astype(jnp.int32) + 1

    def metrics(self, state: TakeoutState, delivered: Array, picked: Array) -> dict:
        """The step's metrics (module docstring) from the state before it and who delivered and picked up."""
        cfg = self.cfg
        job = jnp.maximum(state.job, 0)
        src = jnp.where(delivered, state.source[job], len(self.restaurants))
        per = jnp.zeros(len(self.restaurants) + 1, jnp.float32).at[src].add(1.0)[:-1]
        rate = 100 * per / jnp.maximum(state.per_restaurant, 1)
        info = {"ordered": (state.arrival == state.t).sum().astype(jnp.int32),
                "delivered": delivered.sum().astype(jnp.int32), "picked": picked.sum().astype(jnp.int32),
                "completion": (100 * per.sum() / cfg.n_orders).astype(jnp.float32),
                "completion_mean": rate.mean().astype(jnp.float32)}
        info.update({f"completion_r{k + 1}": rate[k] for k in range(len(self.restaurants))})
        info["order_steps"] = jnp.where(delivered, state.t + 1 - state.arrival[job], 0).sum().astype(jnp.int32)
        return info

    def occupancy(self, bodies: Bodies) -> Array:
        """``int32 [map_size, map_size]``: active agents per map cell."""
        return self.grid.unpad(self.grid.occupancy(bodies.pos, bodies.alive))

    def landmarks(self) -> list[tuple[int, int, str]]:
        """The restaurants ``(x, y, "r<k>")`` in the cells of the ``locations`` map (the board's)."""
        return [(int(x) - 1, int(y) - 1, f"r{k + 1}") for k, (x, y) in enumerate(self.restaurants.tolist())]

    def info_spec(self) -> dict:
        z, f = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
        inner = self.cfg.map_size - 2
        spec = {name: (f if name.startswith("completion") else z) for name in self.metric_names}
        return {**spec, "locations": jnp.zeros((inner, inner), jnp.int32)}

    # ----- observation -----------------------------------------------------------
    def observe(self, state: TakeoutState) -> View:
        cfg, g, b = self.cfg, self.grid, state.bodies
        v, side, size = cfg.view, 2 * cfg.view + 1, cfg.map_size
        rest = jnp.asarray(self.restaurants)
        waiting = jnp.zeros(len(self.restaurants), jnp.int32).at[state.source].add(state.status == 1)
        planes = jnp.zeros((size, size, 4), jnp.uint8)
        planes = planes.at[..., 0].set((g.unpad(b.map) == g.wall).astype(jnp.uint8) * 255)
        planes = planes.at[..., 1].set((jnp.minimum(self.occupancy(b), 5) * 51).astype(jnp.uint8))
        planes = planes.at[rest[:, 1], rest[:, 0], 2].set(255)
        planes = planes.at[rest[:, 1], rest[:, 0], 3].set((jnp.minimum(waiting, 5) * 51).astype(jnp.uint8))
        board = jnp.pad(planes, ((v, v), (v, v), (0, 0)))
        board = board.at[..., 0].set(jnp.pad(planes[..., 0], v, constant_values=255))  # beyond the map is wall
        win = jax.vmap(lambda p: jax.lax.dynamic_slice(board, (p[1], p[0], 0), (side, side, 4)))(b.pos)  # [n, S, S, 4]
        carrying = b.alive & (state.phase == CARRYING)
        guided = b.alive & (state.phase == GUIDED)
        off = jnp.arange(side) - v
        seen = state.customer - b.pos  # the customer relative to the agent
        cust = (off[None, :, None] == seen[:, None, None, 1]) & (off[None, None, :] == seen[:, None, None, 0])
        cust = cust & carrying[:, None, None]
        target = jnp.where(carrying[:, None], state.customer, rest[state.source[jnp.maximum(state.job, 0)]])
        d = jnp.where((carrying | guided)[:, None], target - b.pos, 0)
        scale = 255 / max(size - 3, 1)
        flat = jnp.stack([jnp.maximum(d[:, 0], 0), jnp.maximum(-d[:, 0], 0), jnp.maximum(d[:, 1], 0),
                          jnp.maximum(-d[:, 1], 0)], -1) * scale
        flat = jnp.concatenate([flat, 255.0 * jnp.stack([guided, carrying], -1)], -1).astype(jnp.uint8)  # [n, 6]
        obs = jnp.concatenate([win, (cust * 255).astype(jnp.uint8)[..., None],
                               jnp.broadcast_to(flat[:, None, None, :], (g.n, side, side, 6))], -1)
        obs = jnp.where(b.alive[:, None, None, None], obs, 0)
        mask = jnp.where(guided[:, None], jnp.arange(len(MOVES)) == self.guide(state)[:, None], b.alive[:, None])
        mask = mask.at[:, self.noop].set(mask[:, self.noop] | ~b.alive)
        view = self.agents_view(b, state.phase / 2, jnp.minimum(waiting, 5) / 5, obs=obs)
        return view.replace(action_mask=mask)

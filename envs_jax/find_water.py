"""Find-water (GCTDE-UDAN paper, Sec. V-B, Fig. 6(b), Table VI): every agent must reach a water source of its own.

The paper's second physical experiment: a 9 x 9 grid split along y into the agents' start
area, an obstacle area and the water area; "the number of water sources is the same as the
number of agents. Due to the limited number of water sources, agents need to cooperate and
keep in formation to make each agent drink water". Here the 9 x 9 grid is the *interior* of a
walled ``map_size`` = 11 map (``map_size`` counts the wall border, as in every grid world); its
rows ``y = 1 .. 9`` are the three areas, from the top: ``start_rows`` (3) rows of start area,
the obstacle area, ``water_rows`` (3) rows of water area. Each episode draws:

* the agent count uniformly from ``n_agents`` (default 1-5, in ``n_max`` = 5 slots; slots
  beyond the count are inactive: zero observation, reward and state, "stay" only);
* the obstacle count uniformly from ``n_obstacles`` (default 0-14) and that many distinct
  random cells of the obstacle area made wall;
* as many water sources as agents (``n_sources`` = None; an int or a range draws its own
  count), on distinct random cells of the water area: cells of the engine's cell kind
  ``"water"`` (floor a body can stand on, :mod:`envs_jax.grid`);
* the agents' cells, uniformly among the free cells of the start area.

Rules per step (the engine's moves): agents are 1 x 1 with speed 1 and no attack, 5 actions
(up, left, stay, right, down: 0-4); moves are simultaneous, the lowest slot wins a contested
cell, swaps and moves into a wall, an obstacle or another agent fail. After the moves an agent
standing on a water source drinks: it receives ``drink_reward`` (+1); every active agent also
receives ``step_penalty`` (0). One body fits in a cell, so a source serves one agent at a
time: with as many sources as agents, the team drinks fully only when every agent holds a
source of its own, and an agent that takes another's nearest source, or blocks a gap between
obstacles, costs the team. Nothing ends an episode early: it is truncated after ``max_steps``
(50) steps.

The reward rule is this world's own: the paper's sentence giving it is cut off
(``reference/paper_details.md``, item 4). Under it an agent that reaches a free source in ``d``
steps scores ``max_steps - d + 1`` (it drinks on the step it arrives): ``d`` is at least 4 from
the lowest start row to the highest water row and its nearest source is about 7 steps away on
average with no obstacles, so about 44 of 50, the scale of the
paper's Table VI (about 42 per agent with no walls, falling to about 32 with 14).

Observation: the engine's view, ``uint8 [7, 7, 4]`` (``obs_channels``: ``wall``,
``own_presence``, ``own_hp``, ``water``; the hp channel is constant; obstacles read as wall;
multiply by ``obs_scale`` = 1/255). Global state (``View.state``), flat ``float32``:
``3 * n_max + 2 * (map_size - 2) ** 2`` entries (177 by default): per slot ``(x, y, active)``
with ``x, y`` over ``map_size - 1`` (zero for an inactive slot), then the interior cells
row-major, 1 where an obstacle stands, then the same for the water sources. Positions are the
cells over ``map_size - 1`` (``pos_extent``). ``info["drinking"]`` counts the agents on a source
after the step (summed by ``EpisodeStats`` to the agent-steps spent drinking).

Choices where the paper is silent (all configurable): the reward rule above; the areas'
heights (3 rows each); up is the start and down the water; obstacles only in the obstacle
area, where they may cut agents off from every source (with 14 obstacles in its 27 cells about
a fifth of the episodes have one, see experiments/README.md; such an agent scores 0); the view
only as observation. The optimal return is not known in
general (it depends on the draw); with one agent and no obstacles it is ``max_steps + 1`` minus
the agent's shortest distance to a source.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Step, View, agent_range, build_config, check_int, count_range, draw_count
from envs_jax.grid import Bodies, BodyType
from envs_jax.teams import GridAgentsEnv


@dataclass(frozen=True)
class FindWaterConfig:
    """Parameters of Find-water; the defaults are the paper's where it gives them."""

    map_size: int = 11  # with the wall border: a 9 x 9 interior
    n_agents: int | tuple[int, int] = (1, 5)
    n_max: int = 5
    n_sources: int | tuple[int, int] | None = None  # None: as many as agents
    n_obstacles: int | tuple[int, int] = (0, 14)
    start_rows: int = 3  # the top interior rows: where the agents start
    water_rows: int = 3  # the bottom interior rows: where the sources are
    max_steps: int = 50
    view: float = 3.0
    speed: float = 1.0
    drink_reward: float = 1.0  # per agent per step on a source
    step_penalty: float = 0.0  # per active agent per step


@struct.dataclass
class FindWaterState:
    bodies: Bodies  # the agents; ``bodies.kinds`` holds the water sources
    n_agents: Array  # [] int32
    n_sources: Array  # [] int32
    n_obstacles: Array  # [] int32
    t: Array  # [] int32


class FindWater(GridAgentsEnv):
    """Find-water: each agent earns ``drink_reward`` on every step it stands on a water source."""

    name = "find_water"
    small = {"n_agents": (1, 3), "n_max": 4}
    ends_early = False  # only truncation

    def __init__(self, **overrides):
        cfg = build_config(FindWaterConfig, overrides, self.name)
        for f, lo in (("map_size", 5), ("n_max", 1), ("max_steps", 1), ("start_rows", 1), ("water_rows", 1)):
            check_int(f, getattr(cfg, f), lo)
        inner = cfg.map_size - 2
        middle = inner - cfg.start_rows - cfg.water_rows
        if middle < 1:
            raise ValueError(f"start_rows={cfg.start_rows} and water_rows={cfg.water_rows} leave no obstacle area"
                             f" in the {inner} interior rows of map_size={cfg.map_size}")
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        self.source_range = (None if cfg.n_sources is None else count_range("n_sources", cfg.n_sources, minimum=1))
        self.obstacle_range = count_range("n_obstacles", cfg.n_obstacles)
        for what, need, rows in (("n_max", cfg.n_max, cfg.start_rows),
                                 ("the sources", (self.source_range or self.agent_range)[1], cfg.water_rows),
                                 ("n_obstacles", self.obstacle_range[1], middle)):
            if need > rows * inner:
                raise ValueError(f"{what} needs {need} cells, its area has {rows} x {inner}")
        y = np.arange(cfg.map_size)[:, None] * np.ones((1, cfg.map_size), int)
        self.areas = {"start": y <= cfg.start_rows, "water": y > inner - cfg.water_rows,
                      "obstacles": (y > cfg.start_rows) & (y <= inner - cfg.water_rows)}
        self.set_grid(cfg, BodyType("agent", view_range=cfg.view, speed=cfg.speed), state_extra=2 * inner**2,
                      kinds=("water",))

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> FindWaterState:
        k_n, k_src, k_obs, k_obs_cells, k_src_cells, k_spawn = jax.random.split(key, 6)
        g = self.grid
        n = draw_count(k_n, *self.agent_range)
        n_src = n if self.source_range is None else draw_count(k_src, *self.source_range)
        n_obs = draw_count(k_obs, *self.obstacle_range)
        m = jnp.asarray(g.base_map())
        if self.obstacle_range[1]:
            m = g.add_walls(m, g.random_cells(k_obs_cells, self.obstacle_range[1], n_obs, self.areas["obstacles"]))
        most = (self.source_range or self.agent_range)[1]
        water = g.mark(jnp.asarray(g.base_kinds()), g.random_cells(k_src_cells, most, n_src, self.areas["water"]),
                       "water")
        m, pos, placed = g.place(k_spawn, m, jnp.arange(g.n) < n, region=self.areas["start"])
        bodies = Bodies(map=m, pos=pos, hp=jnp.ones(g.n, jnp.float32), alive=placed, kinds=water)
        return FindWaterState(bodies=bodies, n_agents=n, n_sources=n_src, n_obstacles=n_obs,
                              t=jnp.zeros((), jnp.int32))

    def transition(self, key: Array, state: FindWaterState, actions: Array) -> tuple[FindWaterState, Step]:
        cfg, g = self.cfg, self.grid
        acted = state.bodies.alive
        bodies, _ = g.step(state.bodies, actions)
        drinking = g.on_kind(bodies, "water") & acted
        reward = jnp.where(acted, cfg.step_penalty + cfg.drink_reward * drinking, 0.0).astype(jnp.float32)
        t = state.t + 1
        step = Step(reward=reward, terminated=jnp.asarray(False), truncated=t >= cfg.max_steps,
                    info={"drinking": drinking.sum().astype(jnp.int32)})
        return state.replace(bodies=bodies, t=t), step

    def info_spec(self) -> dict:
        return {"drinking": jnp.zeros((), jnp.int32)}

    def observe(self, state: FindWaterState) -> View:
        g, b = self.grid, state.bodies
        return self.agents_view(b, g.unpad(b.map)[1:-1, 1:-1] == g.wall, g.kind_cells(b.kinds, "water")[1:-1, 1:-1])

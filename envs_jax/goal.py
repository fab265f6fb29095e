"""Goal: each agent walks to its own goal cell and leaves (a tiny world with a known optimum).

A walled ``map_size`` x ``map_size`` map (default 7, so a 5 x 5 interior) without
obstacles holds ``n_agents`` agents (drawn per episode from the range, default 1-3).
Rules per step:

* an agent (1 x 1 body, speed 1) takes one of the engine's 5 moves: up, left, stay,
  right, down (actions 0-4); there are no attacks. Agents block each other by the
  engine's move rules (simultaneous moves, the lowest slot wins a contested cell, no
  swaps, no moving into a cell vacated in the same step); a move into a wall fails;
* an active agent that is not on its goal after the moves receives ``step_penalty``
  (-0.05); an agent that steps onto its goal receives ``goal_reward`` (+1) instead and
  leaves the episode: it is removed from the map (others may then pass through) and its
  slot is inactive from the next observation on;
* the episode terminates when every agent has arrived and is truncated after
  ``max_steps`` (20) steps.

Each episode draws the agents' start cells and goal cells uniformly among the interior
cells, all distinct: no agent starts on a goal and no two agents share a goal.

Observation (float32, per agent): ``(x, y, goal x, goal y) / (map_size - 1)``, so in
``[0, 1]``; with ``local_view=True`` followed by the 3 x 3 cells around the agent
(row-major, north row first), 1.0 where the cell is a wall or another agent. Zero for
inactive slots. ``obs_channels`` names them: ``x, y, goal_x, goal_y`` and ``blocked_nw``,
``blocked_n``, ... ``blocked_se``. Global state: the four coordinates of every slot,
``[n_max * 4]`` (zero for inactive). Positions (``TimeStep.pos``) are ``(x, y) / (map_size - 1)``
(``pos_extent`` ``map_size - 1`` cells).

Known optimum: an agent at Manhattan distance ``d`` from its goal that walks straight
there earns ``goal_reward + step_penalty * (d - 1)``, i.e. ``1 - 0.05 (d - 1)`` with the
defaults (exact for one agent; several agents may block each other, so for them it is
an upper bound); :meth:`Goal.optimal_return` gives its mean over the agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Env, Step, View, agent_mean, agent_range, build_config, check_int, draw_count
from envs_jax.grid import Bodies, BodyType, Grid, Group

WINDOW = np.asarray([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], np.int32)  # 3 x 3, row-major
WINDOW_NAMES = tuple(f"blocked_{d}" for d in ("nw", "n", "ne", "w", "c", "e", "sw", "s", "se"))  # y grows south


@dataclass(frozen=True)
class GoalConfig:
    """Parameters of the goal world."""

    map_size: int = 7
    n_agents: int | tuple[int, int] = (1, 3)
    n_max: int = 3
    max_steps: int = 20
    step_penalty: float = -0.05
    goal_reward: float = 1.0
    local_view: bool = False  # append the 3 x 3 neighbourhood (walls and other agents) to the observation


@struct.dataclass
class GoalState:
    bodies: Bodies  # agents on the map; ``alive`` is "not yet arrived"
    goal: Array  # [n_max, 2] int32 (x, y) of each agent's goal
    n_agents: Array  # [] int32
    t: Array  # [] int32


class Goal(Env):
    """Every agent must reach its own goal cell; arrived agents leave the episode."""

    name = "goal"
    small = {"n_agents": (1, 2), "n_max": 3}
    obs_dtype = jnp.float32
    obs_scale = 1.0

    def __init__(self, **overrides):
        cfg = build_config(GoalConfig, overrides, "goal")
        for f, lo in (("map_size", 3), ("n_max", 1), ("max_steps", 1)):
            check_int(f, getattr(cfg, f), lo)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        interior = (cfg.map_size - 2) ** 2
        if 2 * cfg.n_max > interior / 2:
            raise ValueError(f"map_size={cfg.map_size} too small: {cfg.n_max} agents and their goals need"
                             f" {2 * cfg.n_max} cells, more than half of the {interior} interior cells")
        if not isinstance(cfg.local_view, bool):
            raise ValueError(f"local_view must be a bool, got {cfg.local_view!r}")
        body = BodyType("agent", view_range=1.0)
        self.cfg = cfg
        self.grid = Grid(cfg.map_size, cfg.map_size, (Group(body, 0, cfg.n_max),))
        self.n_max = cfg.n_max
        self.num_actions = body.num_actions
        self.noop = body.noop
        self.obs_shape = (4 + 9 * cfg.local_view,)
        self.obs_channels = ("x", "y", "goal_x", "goal_y") + WINDOW_NAMES * cfg.local_view
        self.state_shape = (4 * cfg.n_max,)
        self.max_steps = cfg.max_steps
        self.pos_extent = float(cfg.map_size - 1)

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> GoalState:
        k_n, k_agents, k_goals = jax.random.split(key, 3)
        g = self.grid
        n = draw_count(k_n, *self.agent_range)
        active = jnp.arange(g.n) < n
        m, pos = g.spawn(k_agents, jnp.asarray(g.base_map()), active)
        # goals: free cells of a map where the agents' cells are walls (a second spawn, then discarded)
        _, goal = g.spawn(k_goals, g.add_walls(m, pos), active)
        bodies = Bodies(map=m, pos=pos, hp=jnp.ones(g.n, jnp.float32), alive=active)
        return GoalState(bodies=bodies, goal=goal, n_agents=n, t=jnp.zeros((), jnp.int32))

    def transition(self, key: Array, state: GoalState, actions: Array) -> tuple[GoalState, Step]:
        cfg, g = self.cfg, self.grid
        acted = state.bodies.alive
        bodies, _ = g.step(state.bodies, actions)
        arrived = acted & (bodies.pos == state.goal).all(-1)
        reward = jnp.where(arrived, cfg.goal_reward, jnp.where(acted, cfg.step_penalty, 0.0)).astype(jnp.float32)
        alive = acted & ~arrived
        bodies = bodies.replace(map=g.erase(bodies.map, bodies.pos, arrived), alive=alive)
        t = state.t + 1
        terminated = ~alive.any()
        step = Step(reward=reward, terminated=terminated, truncated=(t >= cfg.max_steps) & ~terminated,
                    info={"arrived": arrived.sum().astype(jnp.int32)})
        return state.replace(bodies=bodies, t=t), step

    def info_spec(self) -> dict:
        return {"arrived": jnp.zeros((), jnp.int32)}

    def observe(self, state: GoalState) -> View:
        g = self.grid
        active = state.bodies.alive
        scale = 1.0 / (self.cfg.map_size - 1)
        coords = jnp.concatenate([state.bodies.pos, state.goal], -1).astype(jnp.float32) * scale
        coords = jnp.where(active[:, None], coords, 0.0)
        obs = coords
        if self.cfg.local_view:
            codes = state.bodies.map[g.flat(state.bodies.pos[:, None, :] + jnp.asarray(WINDOW))]  # [n, 9]
            own = jnp.arange(g.n, dtype=codes.dtype)[:, None]
            blocked = (codes != g.empty) & (codes != own)
            obs = jnp.concatenate([coords, jnp.where(active[:, None], blocked, False).astype(jnp.float32)], -1)
        mask = jnp.zeros((g.n, self.num_actions), bool).at[:, self.noop].set(True) | active[:, None]
        return View(obs=obs, active=active, action_mask=mask, state=coords.reshape(-1), pos=coords[:, :2])

    # ----- known optimum ------------------------------------------------------------
    def optimal_return(self, state: GoalState) -> Array:
        """Mean over the agents still on the map of the return of walking straight to the goal.

        ``goal_reward + step_penalty * (d - 1)`` for an agent at Manhattan distance ``d``
        from its goal when ``d`` fits in the steps left, else ``step_penalty`` per step
        left. Exact for a lone agent; several agents may block each other.
        """
        cfg = self.cfg
        d = jnp.abs(state.bodies.pos - state.goal).sum(-1)
        left = cfg.max_steps - state.t
        ret = jnp.where(d <= left, cfg.goal_reward + cfg.step_penalty * (d - 1), cfg.step_penalty * left)
        return agent_mean(ret, state.bodies.alive)

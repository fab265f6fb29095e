"""Surrounded (GCTDE-UDAN paper, Sec. V-B, Fig. 6(a), Table V): the agents close in on a moving target.

The paper's physical experiment: a 2.8 x 2.8 m arena rasterised to a 9 x 9 grid, 1-4 cars
and 0-10 obstacles, one moving target. Here the 9 x 9 grid is the *interior* of a walled
``map_size`` = 11 map (the engine's maps carry a wall border, and ``map_size`` counts it, as
in every other grid world). Each episode draws:

* the agent count uniformly from ``n_agents`` (default 1-4, in ``n_max`` = 4 slots; slots
  beyond the count are inactive: zero observation, reward and state, "stay" only);
* the obstacle count uniformly from ``n_obstacles`` (default 0-10, an int or an inclusive
  range) and that many *distinct* random interior cells made wall (the largest count is
  drawn every time and the extra cells are left off, so shapes stay static);
* one target (``n_target`` = 1 in ``n_max_target`` = 1 slot);
* the bodies' cells, uniformly among the free ones.

Rules per step (the engine's, :mod:`envs_jax.grid`):

* agents and the target are 1 x 1 with speed 1 and no attack: 5 actions, the moves up,
  left, stay, right, down (0-4). Moves are simultaneous; the lowest slot (an agent before
  the target) wins a contested cell; swaps and moves into a cell being vacated fail; a move
  into a wall, an obstacle or a body fails. So a target whose four neighbour cells are all
  agents, walls or obstacles cannot move (``info["trapped"]``);
* after the moves, an agent in a cell edge-adjacent to the target (Manhattan distance 1;
  ``diagonal=True`` also counts the four diagonal cells) receives ``adjacent_reward`` (+1);
  an agent not adjacent receives ``away_penalty`` (-1) on every ``away_every``-th (4th) step
  of the episode, i.e. on the steps with ``t % 4 == 3`` where ``t`` counts the steps before
  this one (steps 4, 8, ..., 48: at most 12 penalties in 50 steps), and 0 on the others;
* the target's reward is ``target_penalty`` (-1) on every step that ends with at least one
  agent adjacent (``target_per_agent=True``: -1 per adjacent agent);
* nothing ends an episode early: it is truncated after ``max_steps`` (50) steps.

Teams (:mod:`envs_jax.teams`): by default the agents learn (``learner_team="agents"``) and
the target follows ``opponent``: the scripted ``"flee"`` (default; a step away from the
agents it sees, never into a cell it sees taken, a random free move or "stay" when it sees
none), ``"random"`` (uniform over its 5 moves; blocked ones fail) or a
:class:`~envs_jax.teams.PolicyOpponent`. With ``learner_team="target"`` the target is the
agent axis (1 slot, ``3 x 3`` views, the target's reward) and the agents follow
``"random"`` or a policy. Views: agents see 3 (``7 x 7 x 5``), the target 1 (``3 x 3 x 5``,
inside the circle only its four neighbours), with the engine's channels (``obs_channels``:
wall, own team's presence and hp, the other team's presence and hp; hp is constant);
obstacles read as wall. Positions are the cells over ``map_size - 1`` (``pos_extent``). The
optimal return is not known (it depends on the spawn, the obstacles and the target's moves).

Global state (``View.state``, the same whichever team learns), flat ``float32``:
``3 * (n_max + n_max_target)`` entries, for every slot, agents first, then the target,
``(active, x, y)`` with ``x, y`` over ``map_size - 1`` (zero for a slot with no body), then
the ``(map_size - 2) ** 2`` interior cells row-major, 1 where an obstacle stands (96 entries
by default).

Metrics (``info``, per step): ``adjacent`` (agents adjacent to the target after the step),
``target_score`` (the target's reward this step, averaged over the targets) and ``trapped``
(targets whose four neighbour cells are all taken after the step).

Choices where the paper is silent or ambiguous (all configurable):

* adjacency is the four edge neighbours: the target moves in four directions, so four agents
  on its four sides (or fewer, with walls and obstacles) take its mobility ("surround the
  target and lose its mobility to obtain the maximum return");
* the score is paid after the moves, on every step the agent is adjacent; the -1 every four
  steps follows the episode clock (not a per-agent count of steps away);
* obstacles: the prose says 0-10, Table V has rows 0-9 (``reference/paper_details.md``
  item 2); default 0-10. Obstacles may wall off part of the map;
* the target's policy is not stated: it flees (the scripted ``"flee"``);
* the target's score: Table V's lower half ("goal score", -32 to -39, less negative with
  more agents) matches neither reading of the rules (paper_details item 3: the agents' -1
  every four steps gives at most -12.5 in 50 steps). Here the target loses 1 per step while
  caught, on the scale of the table (0 to -50 in 50 steps); its trend with the agent count
  is not reproduced by construction;
* observations are the view only (no MAgent feature vector; the cars' camera map is masked
  to a partial view, as here).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, View, count_range, draw_count
from envs_jax.grid import Bodies, BodyType, Outcome
from envs_jax.teams import GridTeamsEnv, Opponent

EDGE = np.asarray([(0, -1), (-1, 0), (1, 0), (0, 1)], np.int32)  # the four edge neighbours
DIAGONAL = np.asarray([(-1, -1), (1, -1), (-1, 1), (1, 1)], np.int32)


@dataclass(frozen=True)
class SurroundConfig:
    """Parameters of Surrounded; the defaults are the paper's where it gives them."""

    map_size: int = 11  # with the wall border: a 9 x 9 interior
    n_agents: int | tuple[int, int] = (1, 4)
    n_max: int = 4  # agent slots
    n_target: int | tuple[int, int] | None = 1  # None: as many as agents
    n_max_target: int | None = 1  # target slots; None: n_max
    n_obstacles: int | tuple[int, int] = (0, 10)  # random obstacle cells, the count drawn per episode
    max_steps: int = 50
    agent_view: float = 3.0
    agent_speed: float = 1.0
    target_view: float = 1.0
    target_speed: float = 1.0
    adjacent_reward: float = 1.0  # per agent per step adjacent to the target
    away_penalty: float = -1.0  # per agent not adjacent, on every away_every-th step
    away_every: int = 4
    diagonal: bool = False  # True: the diagonal cells count as adjacent too
    target_penalty: float = -1.0  # the target's reward per step caught
    target_per_agent: bool = False  # True: target_penalty per adjacent agent
    opponent: str | Opponent = "flee"  # drives the team that does not learn
    learner_team: str = "agents"  # "agents" | "target": the team seen as the agents


@struct.dataclass
class SurroundState:
    bodies: Bodies
    n_agents: Array  # [] int32
    n_target: Array  # [] int32
    n_obstacles: Array  # [] int32: obstacle cells this episode
    t: Array  # [] int32


class Surround(GridTeamsEnv):
    """Surrounded; the agents are the ``learner_team`` (the agents by default), the target follows ``opponent``."""

    name = "surround"
    small = {"n_agents": (1, 3), "n_max": 4}
    ends_early = False  # only truncation: no body ever leaves the map
    scripted = {"flee": ("target", "flee")}
    config = SurroundConfig
    state_type = SurroundState
    team_names = ("agents", "target")
    int_options = (*GridTeamsEnv.int_options, ("away_every", 1))

    def max_walls(self, cfg: SurroundConfig) -> int:
        """The largest obstacle count (checked against the interior)."""
        hi = count_range("n_obstacles", cfg.n_obstacles)[1]
        if hi >= (cfg.map_size - 2) ** 2:
            raise ValueError(f"n_obstacles={cfg.n_obstacles!r} does not fit the {(cfg.map_size - 2) ** 2} interior"
                             f" cells of map_size={cfg.map_size}")
        return hi

    def __init__(self, **overrides: Any):
        super().__init__(**overrides)
        self.obstacle_range = count_range("n_obstacles", self.cfg.n_obstacles)
        g = self.grid
        self.state_shape = (3 * g.n + (g.height - 2) * (g.width - 2),)

    def body_types(self, cfg: SurroundConfig) -> tuple[BodyType, BodyType]:
        agent = BodyType("agent", view_range=cfg.agent_view, speed=cfg.agent_speed)
        return agent, BodyType("target", view_range=cfg.target_view, speed=cfg.target_speed)

    # ----- episode ------------------------------------------------------------------
    def draw_walls(self, key: Array, m: Array) -> tuple[Array, dict]:
        """The episode's obstacle count and that many distinct random interior cells made wall."""
        k_count, k_cells = jax.random.split(key)
        n_obs = draw_count(k_count, *self.obstacle_range)
        if self.n_walls:
            m = self.grid.add_walls(m, self.grid.random_cells(k_cells, self.n_walls, n_obs))
        return m, {"n_obstacles": n_obs}

    # ----- rules --------------------------------------------------------------------
    def adjacency(self, bodies: Bodies) -> Array:
        """``bool [n_max, n_max_target]``: agent ``i`` is next to target ``j`` (both on the map)."""
        ag, tg = self.team_slots
        d = jnp.abs(bodies.pos[ag][:, None, :] - bodies.pos[tg][None, :, :])  # [n, m, 2]
        near = (d.max(-1) == 1) if self.cfg.diagonal else (d.sum(-1) == 1)
        return near & bodies.alive[ag][:, None] & bodies.alive[tg][None, :]

    def trapped(self, bodies: Bodies) -> Array:
        """``bool [n_max_target]``: the target's four neighbour cells are all taken (walls, obstacles, bodies)."""
        g, tg = self.grid, self.team_slots[1]
        cells = bodies.map[g.flat(bodies.pos[tg][:, None, :] + EDGE)]  # [m, 4]
        return (cells != g.empty).all(-1) & bodies.alive[tg]

    def team_rewards(self, world: SurroundState, bodies: Bodies, out: Outcome) -> tuple[Array, Array, dict]:
        """The scores read the positions after the moves; the away penalty the episode clock before the step."""
        cfg, (ag, tg) = self.cfg, self.team_slots
        near = self.adjacency(bodies)
        adjacent = near.any(1)
        fined = world.t % cfg.away_every == cfg.away_every - 1  # the 4th, 8th, ... step of the episode
        agent_reward = jnp.where(adjacent, cfg.adjacent_reward, jnp.where(fined, cfg.away_penalty, 0.0))
        caught = near.sum(0)
        target_reward = cfg.target_penalty * (caught if cfg.target_per_agent else caught > 0)
        acted = world.bodies.alive
        info = {
            "adjacent": (adjacent & acted[ag]).sum().astype(jnp.int32),
            "target_score": (jnp.where(acted[tg], target_reward, 0.0).sum()
                             / jnp.maximum(acted[tg].sum(), 1)).astype(jnp.float32),
            "trapped": self.trapped(bodies).sum().astype(jnp.int32),
        }
        return agent_reward, target_reward, info

    def info_spec(self) -> dict:
        return {"adjacent": jnp.zeros((), jnp.int32), "target_score": jnp.zeros((), jnp.float32),
                "trapped": jnp.zeros((), jnp.int32)}

    def observe_team(self, world: SurroundState, team: int, with_obs: bool = True) -> View:
        g, b = self.grid, world.bodies
        scale = jnp.asarray([g.width - 1, g.height - 1], jnp.float32)
        slots = jnp.concatenate([jnp.ones((g.n, 1)), b.pos / scale], -1)
        slots = jnp.where(b.alive[:, None], slots, 0.0).reshape(-1)
        obstacles = (g.unpad(b.map)[1:-1, 1:-1] == g.wall).reshape(-1)
        state = jnp.concatenate([slots, obstacles]).astype(jnp.float32)
        return self.team_view(b, team, with_obs, state)

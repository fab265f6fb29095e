"""Cooperative Queue (GCTDE-UDAN paper, Sec. V-A, Fig. 5(b)): the agents must line up.

A walled 30 x 30 map holds ``n_agents`` agents (drawn per episode, default 3-5, in
``n_max`` = 5 slots). Rules per step:

* an agent (1 x 1 body, view 5, speed 1, no attack) takes one of the engine's 5 moves:
  up, left, stay, right, down (actions 0-4), under the engine's move rules (simultaneous
  moves, the lowest slot wins a contested cell, no swaps, a move into a wall or an agent
  fails);
* every active agent receives ``step_penalty`` (-0.2);
* after the moves, if the active agents stand in one line, every one of them also
  receives ``line_reward`` (+1), so a step in line nets +0.8 each. The reward is
  all-or-nothing for the team ("No agent can be lazy and not work; otherwise, all agents
  will lose their rewards");
* nothing ends an episode early: it is truncated after ``max_steps`` (300) steps.

The line is MAgent's ``in_a_line`` event (:meth:`envs_jax.grid.Grid.in_a_line`): all active
agents in one column (the same x, contiguous rows) or in one row (the same y, contiguous
columns), a single segment with no gap; either orientation counts. As in MAgent, fewer
than two agents are always in line (a lone agent earns +0.8 every step). MAgent decides
the orientation from its first two agents; with distinct cells that is the same test.

Each episode draws the count uniformly from ``n_agents``; the agents spawn on uniformly
random distinct free cells (``Grid.place``; active = placed). Slots beyond the count are
inactive for the whole episode: zero observation, reward and state, only "stay" allowed,
their actions ignored. The optional ``walls`` fraction adds random obstacle cells
(default 0).

Observation: the engine's view, ``uint8 [11, 11, 3]`` (``obs_channels``: ``wall``,
``own_presence``, ``own_hp``; the hp channel is constant, agents cannot be hurt; multiply by
``obs_scale`` = 1/255). Global state (for mixers and critics): per slot its cell and active
flag, ``(x / (map_size - 1), y / (map_size - 1), active)``, flattened to ``float32
[3 * n_max]`` (zero for inactive slots). Positions (``TimeStep.pos``) are the cells over
``map_size - 1`` (``pos_extent``). ``info["in_line"]`` is 1 on a step that ends in line
(summed by ``EpisodeStats`` to the steps spent in line).

Choices where the paper is silent: the line follows MAgent's ``in_a_line`` (both
orientations, no gap, a lone agent counts); the +1 is checked after the moves, on every
step the agents are in line (the episode goes on, so they must hold it); no obstacles; 1 x 1
agents; the view only as observation (no MAgent feature vector); the agent counts (the paper
mentions 3- and 5-agent scenarios). The optimal return is not known: it depends on how fast
the agents, spawned at random, can gather into a line around each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, Step, View, agent_range, build_config, check_int, draw_count
from envs_jax.grid import Bodies, BodyType
from envs_jax.teams import GridAgentsEnv


@dataclass(frozen=True)
class QueueConfig:
    """Parameters of Cooperative Queue; the defaults are the paper's."""

    map_size: int = 30
    n_agents: int | tuple[int, int] = (3, 5)
    n_max: int = 5
    walls: float = 0.0  # fraction of the map made of random obstacle cells
    max_steps: int = 300
    view: float = 5.0
    speed: float = 1.0
    step_penalty: float = -0.2
    line_reward: float = 1.0


@struct.dataclass
class QueueState:
    bodies: Bodies
    n_agents: Array  # [] int32
    t: Array  # [] int32


class Queue(GridAgentsEnv):
    """Cooperative Queue: every active agent earns ``line_reward`` on each step they all stand in one line."""

    name = "queue"
    small = {"map_size": 12, "n_agents": (2, 3), "n_max": 4}
    ends_early = False  # only truncation

    def __init__(self, **overrides):
        cfg = build_config(QueueConfig, overrides, "queue")
        for f, lo in (("map_size", 3), ("n_max", 1), ("max_steps", 1)):
            check_int(f, getattr(cfg, f), lo)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        if not 0 <= cfg.walls < 1:
            raise ValueError(f"walls must be a fraction in [0, 1), got {cfg.walls}")
        hi, inner = self.agent_range[1], cfg.map_size - 2
        if hi > inner:
            raise ValueError(f"map_size={cfg.map_size} too small: a line of {hi} agents needs {hi} interior cells"
                             f" in a row, the interior is {inner} x {inner}")
        need = cfg.n_max + cfg.walls * cfg.map_size**2
        if need > inner**2 / 2:
            raise ValueError(f"map_size={cfg.map_size} too small: agents and walls need {need:.0f} cells,"
                             f" more than half of the {inner**2} interior cells")
        self.set_grid(cfg, BodyType("agent", view_range=cfg.view, speed=cfg.speed))
        self.n_walls = int(round(cfg.walls * cfg.map_size**2))

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> QueueState:
        k_n, k_walls, k_spawn = jax.random.split(key, 3)
        g = self.grid
        n = draw_count(k_n, *self.agent_range)
        m = jnp.asarray(g.base_map())
        if self.n_walls:
            m = g.add_walls(m, g.random_walls(k_walls, self.n_walls))
        m, pos, placed = g.place(k_spawn, m, jnp.arange(g.n) < n)
        bodies = Bodies(map=m, pos=pos, hp=jnp.ones(g.n, jnp.float32), alive=placed)
        return QueueState(bodies=bodies, n_agents=n, t=jnp.zeros((), jnp.int32))

    def transition(self, key: Array, state: QueueState, actions: Array) -> tuple[QueueState, Step]:
        cfg, g = self.cfg, self.grid
        acted = state.bodies.alive
        bodies, _ = g.step(state.bodies, actions)
        line = g.in_a_line(bodies, 0)
        reward = jnp.where(acted, cfg.step_penalty + cfg.line_reward * line, 0.0).astype(jnp.float32)
        t = state.t + 1
        step = Step(reward=reward, terminated=jnp.asarray(False), truncated=t >= cfg.max_steps,
                    info={"in_line": line.astype(jnp.int32)})
        return state.replace(bodies=bodies, t=t), step

    def info_spec(self) -> dict:
        return {"in_line": jnp.zeros((), jnp.int32)}

    def observe(self, state: QueueState) -> View:
        return self.agents_view(state.bodies)

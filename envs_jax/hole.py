"""The limited-resource hole world (Sec. 3 of the hole paper): agents carry balls to the only hole.

A 20 x 20 game board (the *interior* of a walled ``map_size`` = 22 map: the engine's maps carry a
wall border, and ``map_size`` counts it, as in every grid world) holds ``n_agents`` (6) agents,
``n_balls`` balls (tasks) and one hole at the fixed cell ``hole`` (default the board's centre,
reachable from its four neighbours). Each episode draws the balls' cells (distinct, uniformly
among the free interior cells) and the agents' cells (uniformly among the cells left); the hole
stays where it is. Balls are the engine's cell kind ``"ball"`` (floor); the hole is a wall cell.

Rules per step (moves are the engine's: simultaneous, the lowest slot wins a contested cell,
swaps and moves into a wall, the hole or another agent fail). Actions: up, down, left, right
(0-3; there is no "stay").

* **Pick-up.** An agent carrying fewer than ``capacity`` (1) balls that moves onto a ball's cell
  picks the ball up (``pick_reward``, +1) and the ball leaves the board. An agent that is full
  walks over balls.
* **Push.** An agent carrying balls whose move points into the hole (from one of its four
  neighbour cells) pushes every ball it carries into it (``push_reward``, +5 per push) if no
  other carrying agent points into the hole on that step. The move itself fails: the agent stays.
* **Conflicts** (``conflict_reward``, -5 to each agent involved): two or more agents that can
  pick up moving onto the same ball's cell on one step (the engine's winner, the lowest slot,
  still takes the ball), or two or more carrying agents pointing into the hole on one step
  (nobody pushes). ``info["conflicts"]`` counts the conflicts of the step (one per contested
  ball or hole), ``info["ball_conflicts"]`` and ``info["hole_conflicts"]`` each kind.
* **Moving** costs ``move_reward`` (-0.1) on every step an agent neither picks up nor pushes.
* The episode terminates when every ball is in the hole and is truncated after ``max_steps``
  (500) steps. ``info["in_hole"]`` counts the balls pushed in on the step.

Observation (the paper's "20 x 20 x 3 board, masked to the view"): ``uint8 [20, 20, 4]``, the
board in absolute coordinates, with channels ``agent`` (a body there), ``ball`` and ``empty``
(neither) on the cells within Chebyshev distance ``view`` (V = 2 or 4) of the agent and 0
elsewhere, and ``balls_left``: the number of balls still on the board over ``n_balls``, the
same on every cell (the paper gives the agent that count beside its view; a constant plane lets
one CNN read both); ``observe_load=True`` adds a fifth, ``load`` (the balls the agent carries
over ``capacity``), which the paper's agents do not see. Multiply by ``obs_scale`` = 1/255.
Global state (``View.state``), flat ``float32``: per slot ``(x, y, active)`` over ``map_size - 1``,
then per slot the balls it carries over ``capacity``, then the board's ball cells row-major
(``3 * n_max + n_max + 400``).

Choices where the paper is silent (all configurable): ``n_balls`` = 10 (the paper does not give
m); the hole at the board's centre; one ball per agent (``capacity``; the paper's "push all its
tasks" reads as several); who takes a contested ball (the engine's winner) and who pays a
conflict (everyone in it); a failed move costs the move penalty too; the agent count may be a
range (``n_agents``, in ``n_max`` slots; slots beyond the count are inactive). The hole and
whether an agent carries a ball are not in the observation, as in the paper. The optimal return
is not known (it depends on the draw and on the other agents).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Step, View, agent_range, build_config, check_int, count_range, draw_count
from envs_jax.grid import Bodies, BodyType, square_window
from envs_jax.teams import GridAgentsEnv

# the world's actions (up, down, left, right) as the engine's speed-1 moves (up, left, stay, right, down)
MOVES = (0, 4, 1, 3)


@dataclass(frozen=True)
class HoleConfig:
    """Parameters of the hole world; the defaults are the paper's where it gives them (its Table 1)."""

    map_size: int = 22  # with the wall border: a 20 x 20 board
    n_agents: int | tuple[int, int] = 6
    n_max: int = 6
    n_balls: int | tuple[int, int] = 10
    hole: tuple[int, int] | None = None  # (x, y) on the map; None: the board's centre
    capacity: int = 1  # balls an agent can carry
    view: int = 2  # V: the Chebyshev radius of the agent's view
    max_steps: int = 500
    pick_reward: float = 1.0
    push_reward: float = 5.0
    move_reward: float = -0.1
    conflict_reward: float = -5.0
    observe_load: bool = False  # True: a fifth channel, the balls the agent carries over capacity (not the paper's)


@struct.dataclass
class HoleState:
    bodies: Bodies  # the agents; ``bodies.kinds`` holds the balls on the board
    carrying: Array  # [n_max] int32: balls each agent carries
    n_agents: Array  # [] int32
    n_balls: Array  # [] int32: balls this episode
    in_hole: Array  # [] int32: balls pushed in so far
    t: Array  # [] int32


class Hole(GridAgentsEnv):
    """The hole world: pick balls up, push them into the one hole, avoid conflicts over either."""

    name = "hole"
    small = {"map_size": 10, "n_agents": (2, 3), "n_max": 4, "n_balls": 4, "max_steps": 40}

    def __init__(self, **overrides):
        cfg = build_config(HoleConfig, overrides, self.name)
        for f, lo in (("map_size", 5), ("n_max", 1), ("max_steps", 1), ("capacity", 1), ("view", 0)):
            check_int(f, getattr(cfg, f), lo)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        self.ball_range = count_range("n_balls", cfg.n_balls, minimum=1)
        c = cfg.map_size // 2
        hole = (c, c) if cfg.hole is None else tuple(cfg.hole)
        if len(hole) != 2 or not all(2 <= v <= cfg.map_size - 3 for v in hole):
            raise ValueError(f"hole must be an (x, y) cell at least one cell inside the border, so that its four "
                             f"neighbours are on the board (2..{cfg.map_size - 3}), got {cfg.hole!r}")
        inner = cfg.map_size - 2
        if self.ball_range[1] + cfg.n_max > inner**2 - 1:
            raise ValueError(f"n_balls (up to {self.ball_range[1]}) and n_max={cfg.n_max} need more cells than the "
                             f"{inner}x{inner} board has beside the hole")
        self.hole = np.asarray(hole, np.int32)
        self.set_grid(cfg, BodyType("agent", view_range=1.0, speed=1.0), state_extra=cfg.n_max + inner**2,
                      kinds=("ball",))
        self.num_actions = len(MOVES)
        self.noop = 0  # inactive slots have no body: any action does nothing
        self.obs_channels = ("agent", "ball", "empty", "balls_left") + (("load",) if cfg.observe_load else ())
        self.obs_shape = (inner, inner, len(self.obs_channels))
        self.off_hole = np.ones((cfg.map_size, cfg.map_size), bool)
        self.off_hole[hole[1], hole[0]] = False

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> HoleState:
        k_n, k_m, k_balls, k_spawn = jax.random.split(key, 4)
        g = self.grid
        n = draw_count(k_n, *self.agent_range)
        n_balls = draw_count(k_m, *self.ball_range)
        balls = g.random_cells(k_balls, self.ball_range[1], n_balls, self.off_hole)
        m = g.add_walls(jnp.asarray(g.base_map()), self.hole[None])
        # the balls read as wall while the agents are placed, so nobody starts on one
        m, pos, placed = g.place(k_spawn, g.add_walls(m, balls), jnp.arange(g.n) < n)
        m = g.write(m, balls, g.empty)
        bodies = Bodies(map=m, pos=pos, hp=jnp.ones(g.n, jnp.float32), alive=placed,
                        kinds=g.mark(jnp.asarray(g.base_kinds()), balls, "ball"))
        zero = jnp.zeros((), jnp.int32)
        return HoleState(bodies=bodies, carrying=jnp.zeros(g.n, jnp.int32), n_agents=n, n_balls=n_balls,
                         in_hole=zero, t=zero)

    def transition(self, key: Array, state: HoleState, actions: Array) -> tuple[HoleState, Step]:
        cfg, g = self.cfg, self.grid
        acted = state.bodies.alive
        move = jnp.asarray(MOVES)[jnp.clip(actions.astype(jnp.int32), 0, len(MOVES) - 1)]
        dest = state.bodies.pos + jnp.asarray(g.groups[0].body.moves)[move]
        # the hole: carrying agents pointing into it; one alone pushes, two or more conflict
        carrying = acted & (state.carrying > 0)
        at_hole = carrying & (dest == jnp.asarray(self.hole)).all(-1)
        hole_conflict = at_hole.sum() > 1
        pushed = at_hole & ~hole_conflict
        # the balls: agents with room moving onto a ball's cell; two or more on one ball conflict
        dest_cell = g.flat(dest)
        room = acted & (state.carrying < cfg.capacity)
        on_ball = room & (state.bodies.kinds[dest_cell] == g.kind("ball"))
        same = on_ball[:, None] & on_ball[None, :] & (dest_cell[:, None] == dest_cell[None, :])
        ball_conflict = same.sum(1) > 1  # [n]: this agent contested its ball
        bodies, out = g.step(state.bodies, move)
        picked = on_ball & out.moved
        kinds = bodies.kinds.at[jnp.where(picked, dest_cell, g.cells)].set(0, mode="drop")
        first = ball_conflict & ~(same & (jnp.arange(g.n)[None, :] < jnp.arange(g.n)[:, None])).any(1)
        n_in = jnp.where(pushed, state.carrying, 0).sum()
        carried = jnp.where(pushed, 0, state.carrying) + picked
        reward = (cfg.pick_reward * picked + cfg.push_reward * pushed
                  + jnp.where(picked | pushed, 0.0, cfg.move_reward)
                  + cfg.conflict_reward * (ball_conflict | (at_hole & hole_conflict)))
        reward = jnp.where(acted, reward, 0.0).astype(jnp.float32)
        in_hole, t = state.in_hole + n_in, state.t + 1
        n_ball_conflicts = first.sum().astype(jnp.int32)
        n_hole_conflicts = hole_conflict.astype(jnp.int32)
        info = {"conflicts": n_ball_conflicts + n_hole_conflicts, "ball_conflicts": n_ball_conflicts,
                "hole_conflicts": n_hole_conflicts, "in_hole": n_in.astype(jnp.int32)}
        step = Step(reward=reward, terminated=in_hole >= state.n_balls, truncated=t >= cfg.max_steps, info=info)
        return state.replace(bodies=bodies.replace(kinds=kinds), carrying=carried, in_hole=in_hole, t=t), step

    def info_spec(self) -> dict:
        z = jnp.zeros((), jnp.int32)
        return {"conflicts": z, "ball_conflicts": z, "hole_conflicts": z, "in_hole": z}

    def observe(self, state: HoleState) -> View:
        g, b, cfg = self.grid, state.bodies, self.cfg
        board = g.unpad(b.map)[1:-1, 1:-1]
        agent = board < g.n
        ball = g.kind_cells(b.kinds, "ball")[1:-1, 1:-1]
        left = (ball.sum() / jnp.maximum(state.n_balls, 1) * 255).astype(jnp.uint8)
        cells = jnp.stack([agent, ball, ~agent & ~ball], -1).astype(jnp.uint8) * 255  # [H, W, 3]
        seen = square_window(b.pos - 1, cfg.view, board.shape) & b.alive[:, None, None]  # [n, H, W]
        planes = [jnp.broadcast_to(left, b.alive.shape)]
        if cfg.observe_load:
            planes.append((state.carrying * 255 // cfg.capacity).astype(jnp.uint8))
        flat = jnp.where(b.alive[:, None], jnp.stack(planes, -1), 0).astype(jnp.uint8)  # [n, P]
        obs = jnp.concatenate([jnp.where(seen[..., None], cells, 0),
                               jnp.broadcast_to(flat[:, None, None, :], (*seen.shape, len(planes)))], -1)
        return self.agents_view(b, state.carrying / cfg.capacity, ball, obs=obs)

"""Reach: each agent steers a point to its own target in the unit square (continuous actions, known optimum).

``n_agents`` agents (drawn per episode from the range, default 1-3, ``n_max`` 3) live in
the unit square ``[0, 1]^2``; each episode draws every agent's start and target uniformly
in the square. Agents do not interact. Rules per step:

* action spec ``{"move": Box((2,), -1, 1), "stop": Discrete(2)}`` (mixed): an active agent
  moves by ``speed * clip(move, -1, 1)`` (``speed`` 0.1, each coordinate clipped on its own)
  unless ``stop == 1``, when it stays where it is (any other ``stop`` moves); its new
  position is clipped to the square. With ``continuous_only=True`` the spec is a plain
  ``Box((2,), -1, 1)``: actions are a ``[n_max, 2]`` array and every agent moves;
* an active agent receives ``-distance`` from its target after the move;
* agents never leave and episodes never terminate: they are truncated after
  ``max_steps`` (20) steps.

Observation (float32, per agent): ``(x, y, target x, target y)``, zero for inactive slots
(``obs_channels`` ``x, y, target_x, target_y``); positions in ``TimeStep.pos``, in units of
the square's side (``pos_extent`` 1).
Global state: the four numbers of every slot, ``[n_max * 4]``. Action mask: the ``stop``
leaf's, ``[n_max, 2]``: both legal for active agents, only ``stop = 1`` (the no-op) for
inactive slots; ``[n_max, 1]`` and all True with ``continuous_only``. Actions of inactive
slots are ignored.

Known optimum: after ``k`` steps an agent can be anywhere in the square of half-side
``speed * k`` around its start, and moving every coordinate at full speed toward the target
until it is aligned (``move = clip((target - pos) / speed, -1, 1)``, diagonally first, then
straight) reaches the point of that square nearest the target at every ``k`` at once. So
the best return is ``-sum_k || max(|target - start| - speed * k, 0) ||`` over the steps
left, with reward 0 once on the target (stopping there or not);
:meth:`Reach.optimal_return` gives its mean over the agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import (
    Array,
    Box,
    Discrete,
    Env,
    Step,
    View,
    agent_mean,
    agent_range,
    build_config,
    check_int,
    draw_count,
)


@dataclass(frozen=True)
class ReachConfig:
    """Parameters of the reach world."""

    n_agents: int | tuple[int, int] = (1, 3)
    n_max: int = 3
    max_steps: int = 20
    speed: float = 0.1  # distance per step along each coordinate at |move| = 1
    continuous_only: bool = False  # a plain Box((2,), -1, 1) spec without the stop choice


@struct.dataclass
class ReachState:
    pos: Array  # [n_max, 2] float32
    target: Array  # [n_max, 2] float32
    active: Array  # [n_max] bool
    t: Array  # [] int32


class Reach(Env):
    """Every agent steers to its own target; reward is minus the distance left."""

    name = "reach"
    small = {"n_agents": (1, 2), "n_max": 3}
    ends_early = False
    obs_dtype = jnp.float32
    obs_scale = 1.0
    obs_channels = ("x", "y", "target_x", "target_y")
    pos_extent = 1.0

    def __init__(self, **overrides):
        cfg = build_config(ReachConfig, overrides, "reach")
        check_int("n_max", cfg.n_max, 1)
        check_int("max_steps", cfg.max_steps, 1)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        if isinstance(cfg.speed, bool) or not isinstance(cfg.speed, int | float) or not 0 < cfg.speed <= 1:
            raise ValueError(f"speed must be a number in (0, 1], got {cfg.speed!r}")
        if not isinstance(cfg.continuous_only, bool):
            raise ValueError(f"continuous_only must be a bool, got {cfg.continuous_only!r}")
        self.cfg = cfg
        self.n_max = cfg.n_max
        self.num_actions = 1 if cfg.continuous_only else 2
        self.obs_shape = (4,)
        self.state_shape = (4 * cfg.n_max,)
        self.max_steps = cfg.max_steps

    @property
    def action_spec(self) -> Box | dict[str, Box | Discrete]:
        move = Box((2,), -1.0, 1.0)
        return move if self.cfg.continuous_only else {"move": move, "stop": Discrete(2)}

    # ----- episode ----------------------------------------------------------------
    def init_state(self, key: Array) -> ReachState:
        k_n, k_pos, k_target = jax.random.split(key, 3)
        n = draw_count(k_n, *self.agent_range)
        active = jnp.arange(self.n_max) < n
        pos = jnp.where(active[:, None], jax.random.uniform(k_pos, (self.n_max, 2)), 0.0)
        target = jnp.where(active[:, None], jax.random.uniform(k_target, (self.n_max, 2)), 0.0)
        return ReachState(pos=pos, target=target, active=active, t=jnp.zeros((), jnp.int32))

    def transition(self, key: Array, state: ReachState, actions: Any) -> tuple[ReachState, Step]:
        cfg = self.cfg
        move, moves = (actions, state.active) if cfg.continuous_only else \
            (actions["move"], state.active & (actions["stop"] != 1))
        step = cfg.speed * jnp.clip(move.astype(jnp.float32), -1.0, 1.0)
        pos = jnp.where(moves[:, None], jnp.clip(state.pos + step, 0.0, 1.0), state.pos)
        dist = jnp.linalg.norm(pos - state.target, axis=-1)
        reward = jnp.where(state.active, -dist, 0.0).astype(jnp.float32)
        t = state.t + 1
        out = Step(reward=reward, terminated=jnp.asarray(False), truncated=t >= cfg.max_steps, info={})
        return state.replace(pos=pos, t=t), out

    def observe(self, state: ReachState) -> View:
        obs = jnp.where(state.active[:, None], jnp.concatenate([state.pos, state.target], -1), 0.0)
        if self.cfg.continuous_only:
            mask = jnp.ones((self.n_max, 1), bool)
        else:  # stop (action 1) is the no-op, the only choice of an inactive slot
            mask = jnp.stack([state.active, jnp.ones(self.n_max, bool)], -1)
        return View(obs=obs.astype(jnp.float32), active=state.active, action_mask=mask, state=obs.reshape(-1),
                    pos=obs[:, :2].astype(jnp.float32))

    # ----- known optimum ------------------------------------------------------------
    def optimal_return(self, state: ReachState) -> Array:
        """Mean over the active agents of each one's best return from ``state`` over the steps left."""
        cfg = self.cfg
        gap = jnp.abs(state.target - state.pos)  # [n, 2]
        k = jnp.arange(1, cfg.max_steps + 1, dtype=jnp.float32)  # steps ahead
        left = jnp.maximum(gap[:, None, :] - cfg.speed * k[None, :, None], 0.0)  # [n, T, 2]
        dist = jnp.linalg.norm(left, axis=-1) * (k <= cfg.max_steps - state.t)
        return agent_mean(-dist.sum(-1), state.active)

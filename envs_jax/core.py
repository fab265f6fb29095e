"""The environment protocol every world implements.

Agents live on a fixed leading axis of ``n_max`` slots; which slots hold a live agent
is the boolean ``active`` mask. Nothing has a data-dependent shape, so ``reset`` and
``step`` run under ``jax.jit`` and ``jax.vmap``.

A world subclasses :class:`Env` and writes three pure methods:

* ``init_state(key) -> state``: draw an episode (agent count, map, spawn);
* ``transition(key, state, actions) -> (state, Step)``: the rules of one step, giving
  rewards, ``terminated`` and the world's per-step metrics;
* ``observe(state) -> View``: what the agents see, their ``active`` and action masks
  and the optional global state.

``reset`` and ``step`` compose them; the auto-reset wrapper uses the same pieces to
observe only once per step.

Conventions: a slot's reward at a step is non-zero only if the slot was active when
the action was taken (an agent that leaves gets its last reward on the step it
leaves); its observation is non-zero only while it is active. Actions of inactive
slots are ignored.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array


@struct.dataclass
class TimeStep:
    """What the agents receive after ``reset`` or ``step``."""

    obs: Array  # [n_max, *obs_shape], zero for inactive slots
    reward: Array  # [n_max] float32, zero for slots that did not act
    active: Array  # [n_max] bool, slot holds a live agent now
    action_mask: Array  # [n_max, num_actions] bool
    terminated: Array  # [] bool: episode over, do not bootstrap
    truncated: Array  # [] bool: time limit, bootstrap
    state: Array | None  # global state for centralised critics, or None
    info: dict  # per-step metrics of the world

    @property
    def done(self) -> Array:
        return self.terminated | self.truncated


@struct.dataclass
class View:
    """The observation part of a time step (``Env.observe``)."""

    obs: Array
    active: Array
    action_mask: Array
    state: Array | None = None


@struct.dataclass
class Step:
    """The outcome part of a time step (``Env.transition``)."""

    reward: Array
    terminated: Array
    truncated: Array
    info: dict


def agent_range(field: str, value: int | tuple[int, int], n_max: int) -> tuple[int, int]:
    """Validate an agent-count option (an int or an inclusive ``(lo, hi)`` range)."""
    pair = isinstance(value, tuple | list) and len(value) == 2
    if not (is_int(value) or (pair and all(is_int(v) for v in value))):
        raise ValueError(f"{field} must be an int or a (lo, hi) pair of ints, got {value!r}")
    lo, hi = (value, value) if is_int(value) else (int(value[0]), int(value[1]))
    if lo < 1 or hi < lo:
        raise ValueError(f"{field} must satisfy 1 <= lo <= hi, got {value!r}")
    if hi > n_max:
        raise ValueError(f"{field}={value!r} exceeds n_max={n_max}")
    return lo, hi


def is_int(value: Any) -> bool:
    """True for Python and numpy integers (not bools)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def check_int(field: str, value: Any, minimum: int) -> int:
    """Validate an integer option with a lower bound."""
    if not is_int(value) or value < minimum:
        raise ValueError(f"{field} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def draw_count(key: Array, lo: int, hi: int) -> Array:
    """An agent count drawn uniformly from ``[lo, hi]`` (a constant when ``lo == hi``)."""
    if lo == hi:
        return jnp.asarray(lo, jnp.int32)
    return jax.random.randint(key, (), lo, hi + 1, dtype=jnp.int32)


class Env:
    """Base class of every world. Subclasses set ``n_max``, ``obs_shape``, ``num_actions``."""

    name: str = "env"
    n_max: int
    obs_shape: tuple[int, ...]
    obs_dtype: Any = jnp.uint8
    obs_scale: float = 1.0  # multiply observations by this to get their meaning
    num_actions: int
    state_shape: tuple[int, ...] | None = None

    # --- to implement -----------------------------------------------------------
    def init_state(self, key: Array) -> Any:
        raise NotImplementedError

    def transition(self, key: Array, state: Any, actions: Array) -> tuple[Any, Step]:
        raise NotImplementedError

    def observe(self, state: Any) -> View:
        raise NotImplementedError

    def carry_over(self, old: Any, new: Any) -> Any:
        """Fields that survive an automatic reset (e.g. opponent parameters)."""
        return new

    # --- the protocol -----------------------------------------------------------
    def reset(self, key: Array) -> tuple[Any, TimeStep]:
        state = self.init_state(key)
        return state, self._timestep(self.observe(state), self._zero_step())

    def step(self, key: Array, state: Any, actions: Array) -> tuple[Any, TimeStep]:
        state, out = self.transition(key, state, actions)
        return state, self._timestep(self.observe(state), out)

    def _zero_step(self) -> Step:
        info = jax.tree.map(jnp.zeros_like, self.info_spec())
        f = jnp.asarray(False)
        return Step(reward=jnp.zeros(self.n_max, jnp.float32), terminated=f, truncated=f, info=info)

    def info_spec(self) -> dict:
        """Zero-valued example of ``info`` (shapes and dtypes of the world's metrics)."""
        return {}

    @staticmethod
    def _timestep(view: View, out: Step) -> TimeStep:
        return TimeStep(obs=view.obs, reward=out.reward, active=view.active,
                        action_mask=view.action_mask, terminated=out.terminated,
                        truncated=out.truncated, state=view.state, info=out.info)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_max={self.n_max}, obs={self.obs_shape}, actions={self.num_actions})"


def build_config(cls: type, overrides: dict, where: str) -> Any:
    """Instantiate a config dataclass, turning unknown options into ``ValueError``."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown option(s) for {where}: {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**overrides)

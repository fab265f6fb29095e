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

Actions follow the world's :attr:`Env.action_spec`: :class:`Discrete` (``int32 [n_max]``,
the default, ``Discrete(num_actions)``), :class:`Box` (bounded continuous, ``float32
[n_max, *shape]``) or a mixed spec, a flat dict of them (e.g. ``{"move": Box((2,), -1, 1),
"stop": Discrete(2)}``) whose actions are a dict of such arrays. The action mask
``[n_max, num_actions]`` belongs to the spec's one Discrete leaf (a spec holds at most one);
a spec without one has ``num_actions == 1`` and an all-True mask. :func:`sample_actions` draws
random valid actions and :func:`validate` checks actions outside jit.

Conventions: a slot's reward at a step is non-zero only if the slot was active when
the action was taken (an agent that leaves gets its last reward on the step it
leaves); its observation is non-zero only while it is active. Actions of inactive
slots are ignored.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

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
    pos: Array | None = None  # [n_max, 2] float32 positions in [0, 1] (zero if inactive), or None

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
    pos: Array | None = None  # agents' positions scaled to [0, 1], for learners that group by distance


@struct.dataclass
class Step:
    """The outcome part of a time step (``Env.transition``)."""

    reward: Array
    terminated: Array
    truncated: Array
    info: dict


def agent_range(field: str, value: int | tuple[int, int], n_max: int) -> tuple[int, int]:
    """Validate an agent-count option (an int or an inclusive ``(lo, hi)`` range, ``1 <= lo <= hi <= n_max``)."""
    lo, hi = count_range(field, value, 1)
    if hi > n_max:
        raise ValueError(f"{field}={value!r} exceeds n_max={n_max}")
    return lo, hi


def count_range(field: str, value: int | tuple[int, int], minimum: int = 0) -> tuple[int, int]:
    """Validate a count option drawn per episode (an int or an inclusive ``(lo, hi)``, ``minimum <= lo <= hi``)."""
    pair = isinstance(value, tuple | list) and len(value) == 2
    if not (is_int(value) or (pair and all(is_int(v) for v in value))):
        raise ValueError(f"{field} must be an int or a (lo, hi) pair of ints, got {value!r}")
    lo, hi = (int(value), int(value)) if is_int(value) else (int(value[0]), int(value[1]))
    if lo < minimum or hi < lo:
        raise ValueError(f"{field} must satisfy {minimum} <= lo <= hi, got {value!r}")
    return lo, hi


def is_int(value: Any) -> bool:
    """True for Python and numpy integers (not bools)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def check_int(field: str, value: Any, minimum: int) -> int:
    """Validate an integer option with a lower bound."""
    if not is_int(value) or value < minimum:
        raise ValueError(f"{field} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_number(field: str, value: Any, low: float | None = None, high: float | None = None,
                 positive: bool = False) -> float:
    """Validate a finite real option, within ``[low, high]`` where given and ``> 0`` with ``positive``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not math.isfinite(value):
        raise ValueError(f"{field} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{field} must be positive, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{field} must lie in [{low}, {high}], got {value!r}")
    return float(value)


def draw_count(key: Array, lo: int, hi: int) -> Array:
    """An agent count drawn uniformly from ``[lo, hi]`` (a constant when ``lo == hi``)."""
    if lo == hi:
        return jnp.asarray(lo, jnp.int32)
    return jax.random.randint(key, (), lo, hi + 1, dtype=jnp.int32)


def agent_mean(values: Array, active: Array) -> Array:
    """Mean of per-slot ``values [n]`` over the ``active`` slots, ``float32 []`` (0 without any)."""
    n = jnp.maximum(active.sum(), 1).astype(jnp.float32)
    return (jnp.where(active, values, 0.0).sum() / n).astype(jnp.float32)


# ----------------------------------------------------------------------------- action specs
@dataclasses.dataclass(frozen=True)
class Discrete:
    """``n`` discrete actions; one ``int32`` in ``[0, n)`` per slot."""

    n: int

    def __post_init__(self) -> None:
        check_int("Discrete.n", self.n, 1)


@dataclasses.dataclass(frozen=True)
class Box:
    """Bounded continuous actions; one ``float32`` array of ``shape`` in ``[low, high]`` per slot."""

    shape: tuple[int, ...]
    low: float = -1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        shape = tuple(self.shape) if isinstance(self.shape, tuple | list) else None
        if shape is None or not all(is_int(d) and d >= 1 for d in shape):
            raise ValueError(f"Box.shape must be a tuple of positive ints, got {self.shape!r}")
        object.__setattr__(self, "shape", tuple(int(d) for d in shape))
        numbers = all(isinstance(v, int | float | np.number) and not isinstance(v, bool) for v in (self.low, self.high))
        if not (numbers and math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"Box bounds must be finite with low < high, got low={self.low!r}, high={self.high!r}")
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))


ActionSpec = Discrete | Box | dict[str, Discrete | Box]


def spec_leaves(spec: ActionSpec) -> list[Discrete | Box]:
    """The Discrete/Box leaves of a spec in ``jax.tree`` order (sorted keys); checks the spec."""
    leaves = list(spec.values()) if isinstance(spec, dict) else [spec]
    if isinstance(spec, dict) and (not spec or not all(isinstance(k, str) for k in spec)):
        raise ValueError(f"a mixed action spec must be a non-empty dict with str keys, got {spec!r}")
    if not all(isinstance(leaf, Discrete | Box) for leaf in leaves):
        raise ValueError(f"action spec leaves must be Discrete or Box, got {spec!r}")
    if sum(isinstance(leaf, Discrete) for leaf in leaves) > 1:
        raise ValueError(f"an action spec holds at most one Discrete leaf (the action mask's), got {spec!r}")
    return jax.tree.leaves(spec)


def mask_size(spec: ActionSpec) -> int:
    """Width of the action mask: the Discrete leaf's ``n``, or 1 (all True) without one."""
    return next((leaf.n for leaf in spec_leaves(spec) if isinstance(leaf, Discrete)), 1)


def action_shapes(spec: ActionSpec, n: int) -> Any:
    """``jax.ShapeDtypeStruct`` of every action leaf for ``n`` slots (the spec's structure)."""
    spec_leaves(spec)

    def one(leaf):
        if isinstance(leaf, Discrete):
            return jax.ShapeDtypeStruct((n,), jnp.int32)
        return jax.ShapeDtypeStruct((n, *leaf.shape), jnp.float32)

    return jax.tree.map(one, spec)


def sample_actions(spec: ActionSpec, key: Array, n: int, mask: Array | None = None) -> Any:
    """Uniformly random valid actions for ``n`` slots: legal ones under ``mask [n, A]`` for the
    Discrete leaf (all legal without a mask), uniform in ``[low, high]`` for Box leaves."""
    spec_leaves(spec)
    leaves, tree = jax.tree.flatten(spec)
    keys = jax.random.split(key, len(leaves))
    out = []
    for leaf, k in zip(leaves, keys, strict=True):
        if isinstance(leaf, Discrete):
            m = jnp.ones((n, leaf.n), bool) if mask is None else mask
            out.append(jax.random.categorical(k, jnp.where(m, 0.0, -jnp.inf)).astype(jnp.int32))
        else:
            out.append(jax.random.uniform(k, (n, *leaf.shape), jnp.float32, leaf.low, leaf.high))
    return jax.tree.unflatten(tree, out)


def validate(spec: ActionSpec, actions: Any, n: int) -> None:
    """Raise ``ValueError`` unless ``actions`` fit ``spec`` for ``n`` slots.

    Checks the structure, shapes and dtypes (int for Discrete, float for Box) and, for
    concrete arrays, that discrete actions lie in ``[0, n)`` and continuous ones are
    finite (values outside ``[low, high]`` are allowed: each world says what it does with
    them). Meant for host code: under ``jit`` only the static checks apply.
    """
    want, tree = jax.tree.flatten(action_shapes(spec, n))
    got, got_tree = jax.tree.flatten(actions)
    if got_tree != tree:
        raise ValueError(f"actions must have the structure of the action spec {spec!r}, got {got_tree}")
    for leaf, w, a in zip(jax.tree.leaves(spec), want, got, strict=True):
        shape, dtype = getattr(a, "shape", None), getattr(a, "dtype", None)
        if shape is None or tuple(shape) != w.shape:
            raise ValueError(f"actions for {leaf} must be an array of shape {w.shape}, got {shape}")
        kind, word = (jnp.integer, "an int") if isinstance(leaf, Discrete) else (jnp.floating, "a float")
        if not jnp.issubdtype(dtype, kind):
            raise ValueError(f"actions for {leaf} must have {word} dtype, got {dtype}")
        try:
            x = np.asarray(a)
        except jax.errors.TracerArrayConversionError:
            continue  # traced: values are unknown here
        if isinstance(leaf, Discrete) and ((x < 0) | (x >= leaf.n)).any():
            raise ValueError(f"discrete actions must lie in [0, {leaf.n}), got {x.tolist()}")
        if isinstance(leaf, Box) and not np.isfinite(x).all():
            raise ValueError(f"continuous actions must be finite, got {x.tolist()}")


class Env:
    """Base class of every world. Subclasses set ``n_max``, ``obs_shape``, ``num_actions``.

    World metadata every world declares (class or instance attributes):

    * ``max_steps``: the time limit, the step on which an episode still running is
      truncated (every episode has ended by then); ``None`` for a world without one;
    * ``agent_range``: the inclusive ``(lo, hi)`` range of the number of active agents at
      the start of an episode (``(n, n)`` for a fixed count; ``hi <= n_max``);
    * ``obs_channels``: names of the entries of the observation's last axis (the channels
      of a grid view, the features of a vector); ``()`` where they have none. ``channel(name)``
      gives an entry's index, e.g. ``obs[..., env.channel("other_presence")]``;
    * ``pos_extent``: for a world that reports ``TimeStep.pos`` (in ``[0, 1]``), the length
      in world units (grid cells) of one unit of ``pos``, so a distance ``d`` in cells is
      ``d / pos_extent`` in ``pos``; ``None`` for a world without positions;
    * ``optimal_return(state)``: the best mean per-agent return of the episode from ``state``
      on, where the world knows it.

    What the world contract test (``tests/test_contract.py``) reads of a world, so a new world
    needs no entry there:

    * ``small``: overrides giving a small, fast version of the world whose episodes start with
      inactive slots where it has a variable agent count (tests and smoke runs use it);
    * ``ends_early``: whether an episode can terminate before ``max_steps`` (False: only by
      truncation);
    * ``random_start``: whether the start state depends on the key (False: every episode starts
      the same).
    """

    name: str = "env"
    n_max: int
    obs_shape: tuple[int, ...]
    obs_dtype: Any = jnp.uint8
    obs_scale: float = 1.0  # multiply observations by this to get their meaning
    num_actions: int
    state_shape: tuple[int, ...] | None = None
    max_steps: int | None = None
    agent_range: tuple[int, int]
    obs_channels: tuple[str, ...] = ()
    # AutoReset under vmap resets only the envs whose episode ended, gathered into this share of the batch (worlds
    # with a costly reset); 0: the whole batch, on the steps where any ended (cheaper to compile)
    reset_share: float = 0.0
    pos_extent: float | None = None
    small: ClassVar[dict[str, Any]] = {}
    ends_early: ClassVar[bool] = True
    random_start: ClassVar[bool] = True

    def channel(self, name: str) -> int:
        """Index of the observation entry ``name`` on the last axis (``obs_channels``)."""
        if name not in self.obs_channels:
            known = ", ".join(self.obs_channels) or "none"
            raise ValueError(f"{self.name} has no observation channel {name!r}; its channels: {known}")
        return self.obs_channels.index(name)

    def optimal_return(self, state: Any) -> Array:
        """Best mean per-agent return ``float32 []`` of the episode from ``state`` on.

        The mean over the agents active in ``state`` of the return each can still earn
        (``EpisodeStats``' ``mean_return`` for a start state), with the actions the world's
        own docstring names. A world that does not know it keeps this default, which raises
        ``NotImplementedError``.
        """
        raise NotImplementedError(f"{self.name} does not know its optimal return")

    # --- to implement -----------------------------------------------------------
    def init_state(self, key: Array) -> Any:
        raise NotImplementedError

    def transition(self, key: Array, state: Any, actions: Array) -> tuple[Any, Step]:
        raise NotImplementedError

    def observe(self, state: Any) -> View:
        raise NotImplementedError

    @property
    def action_spec(self) -> ActionSpec:
        """What ``step`` accepts as actions; ``Discrete(num_actions)`` unless the world says otherwise."""
        return Discrete(self.num_actions)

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
                        truncated=out.truncated, state=view.state, info=out.info, pos=view.pos)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_max={self.n_max}, obs={self.obs_shape}, actions={self.num_actions})"


def build_config(cls: type, overrides: dict, where: str) -> Any:
    """Instantiate a config dataclass, turning unknown options into ``ValueError``."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown option(s) for {where}: {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**overrides)

"""The list of worlds: ``make("pursuit", **overrides)`` and ``list_envs()``."""

from __future__ import annotations

from collections.abc import Callable

from envs_jax.core import Env
from envs_jax.find_water import FindWater
from envs_jax.goal import Goal
from envs_jax.hole import Hole
from envs_jax.intersection import Intersection
from envs_jax.matrix import MatrixGame, TwoStepGame
from envs_jax.pursuit import Pursuit
from envs_jax.queue import Queue
from envs_jax.reach import Reach
from envs_jax.signal import Signal
from envs_jax.surround import Surround
from envs_jax.swarm import Swarm
from envs_jax.takeout import Takeout
from envs_jax.tiger import Tiger

_REGISTRY: dict[str, Callable[..., Env]] = {
    "pursuit": Pursuit,
    "matrix": MatrixGame,
    "two_step": TwoStepGame,
    "goal": Goal,
    "reach": Reach,
    "signal": Signal,
    "tiger": Tiger,
    "queue": Queue,
    "surround": Surround,
    "find_water": FindWater,
    "hole": Hole,
    "takeout": Takeout,
    "intersection": Intersection,
    "swarm": Swarm,
}


def make(name: str, **overrides) -> Env:
    """Build a registered world with its defaults replaced by ``overrides``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; registered: {', '.join(list_envs())}")
    return _REGISTRY[name](**overrides)


def list_envs() -> list[str]:
    """Names of every registered world."""
    return sorted(_REGISTRY)


def register(name: str, factory: Callable[..., Env]) -> None:
    """Add a world to the registry (for worlds defined outside this package)."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory

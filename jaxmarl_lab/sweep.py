"""Seeds x a hyperparameter grid in one jitted call, sharded over the host devices.

    result = sweep(make_train(cfg, env), seeds=4, grid={"lr": [1e-4, 5e-4]})
    result.metrics["return"]            # [grid points, seeds, updates]

Seed ``i`` is ``jax.random.key(base_seed + i)``: the same key a single run with seed
``base_seed + i`` uses, so seed ``i`` of a sweep equals that single run. The grid's
hyperparameters enter the trainer as traced values (``trainer.train(key, hp)``), so the
whole grid compiles once; the flattened (grid x seed) axis is split over the devices
(two host devices on a 2-core machine, GPUs or hosts unchanged) when it divides: device ``d``
of ``D`` trains runs ``d * n/D .. (d+1) * n/D - 1`` of the flattened axis, with no traffic
between the devices.

Past one process (``jax.distributed``, :mod:`jaxmarl_lab.distributed`) the same call, made by
every process with the same arguments, spans the global devices: each process trains the runs
of its own devices, ``metrics`` are gathered to every process and ``state`` stays global arrays
(:func:`jaxmarl_lab.distributed.gather` brings them to the host).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxmarl_lab.runner import seed_jit, seed_mesh, shard_seeds


def seed_keys(seeds: int, base_seed: int = 0) -> jax.Array:
    """The keys of seeds ``base_seed .. base_seed + seeds - 1``."""
    return jax.vmap(jax.random.key)(jnp.arange(base_seed, base_seed + seeds))


def _place_keys(keys: jax.Array, mesh: Any) -> jax.Array:
    """``shard_seeds(keys, mesh)``, also on a mesh over several processes: ``device_put`` refuses typed
    PRNG keys there (it takes host or uncommitted arrays only), so their raw bits travel and are wrapped
    again on the devices (the same keys)."""
    if mesh is None or not mesh.is_multi_process:
        return shard_seeds(keys, mesh)
    data = shard_seeds(np.asarray(jax.random.key_data(keys)), mesh)
    return jax.random.wrap_key_data(data, impl=jax.random.key_impl(keys))


def _host(x: jax.Array) -> np.ndarray:
    """The whole of ``x`` on the host; an array over several processes' devices is gathered to each."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


@dataclass
class SweepResult:
    names: tuple[str, ...]  # swept hyperparameters
    points: list[tuple[float, ...]]  # one per grid point, in order
    metrics: dict[str, np.ndarray]  # [grid points, seeds, updates]
    state: Any  # final runner states, leading axis grid points * seeds (sharded over the devices)


def sweep(trainer: Any, seeds: int = 1, grid: dict[str, Sequence[float]] | None = None, base_seed: int = 0,
          devices: Sequence[jax.Device] | None = None) -> SweepResult:
    """Train ``seeds`` seeds at every point of ``grid`` in one call of ``trainer.train``."""
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    grid = dict(grid or {})
    for name, values in grid.items():
        if not len(values):
            raise ValueError(f"grid[{name!r}] is empty")
    names = tuple(grid)
    points = list(itertools.product(*grid.values())) if grid else [()]
    n = len(points) * seeds
    keys = jnp.tile(seed_keys(seeds, base_seed), len(points))
    hp = {k: jnp.asarray([p[i] for p in points for _ in range(seeds)], jnp.float32) for i, k in enumerate(names)}
    mesh = seed_mesh(n, devices)
    fn = seed_jit(trainer.train, mesh)
    state, metrics = fn(_place_keys(keys, mesh), shard_seeds(hp, mesh))
    metrics = {k: _host(v).reshape(len(points), seeds, -1) for k, v in metrics.items()}
    return SweepResult(names=names, points=points, metrics=metrics, state=state)

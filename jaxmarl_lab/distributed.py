"""A seed x hyperparameter sweep over several processes (hosts) with ``jax.distributed``.

Every process runs the same command, differing only in ``--process-id``; process 0's host is the
coordinator. They build ONE mesh over all their devices (``jax.devices()`` is global once
:func:`initialize` ran), :func:`jaxmarl_lab.sweep.sweep` splits the flattened (grid x seed) axis over
it, each process trains the runs of its own devices, and process 0 writes the whole result::

    # host 0 (10.0.0.1), the coordinator                     # host 1: the same with --process-id 1
    python -m jaxmarl_lab.distributed --coordinator 10.0.0.1:12355 --num-processes 2 --process-id 0 \\
        --env two_step --algo vdn --seeds 8 --grid lr=1e-4,3e-3 --set total_steps=640 --out sweep.npz

Without ``--coordinator`` it is the same sweep in one process (the single-machine reference).
``--cpu-devices N`` gives each process N CPU devices (``jax_num_cpu_devices``, the same as
``XLA_FLAGS=--xla_force_host_platform_device_count=N``): the CPU backend's cross-process collectives
(gloo, jax's default on CPU) carry the few transfers, so two processes on one machine rehearse a
two-host run. On GPU hosts each process sees its local GPUs and needs no flag.

The split needs grid points x seeds to divide over the global device count (else every process
trains every run on one device of its own, with a warning). The runs of a device are those the same
device would train in one process with as many devices, so the numbers equal, bitwise, one process
with the global device count (``tests/test_distributed.py``); against one device they agree to float
tolerance (``tests/test_multidevice.py``). From Python::

    from jaxmarl_lab import distributed
    distributed.initialize("10.0.0.1:12355", num_processes=2, process_id=0)  # before any computation
    result = sweep(trainer, seeds=8, grid={"lr": [1e-4, 3e-3]})  # the same call on every process
    params = distributed.gather(result.state.params)  # every run's parameters, on every process
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["initialize", "gather", "layout", "save", "load", "main"]


def initialize(coordinator: str | None, num_processes: int = 1, process_id: int = 0, cpu_devices: int | None = None,
               timeout: int = 300) -> None:
    """Join the ``jax.distributed`` run of ``num_processes`` processes (``coordinator``: ``host:port`` of
    process 0; None: a single process, nothing to join). Call it before any JAX computation.

    ``cpu_devices``: the number of CPU devices of this process (the CPU backend); ``timeout``: seconds to
    wait for the other processes."""
    if cpu_devices:
        jax.config.update("jax_num_cpu_devices", int(cpu_devices))
    if coordinator is None:
        if num_processes != 1:
            raise ValueError(f"{num_processes} processes need a coordinator address (host:port of process 0)")
        return
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, initialization_timeout=timeout)


def gather(tree: Any) -> Any:
    """Every leaf's whole value as a host array, on every process (arrays over other processes' devices
    are gathered with ``multihost_utils.process_allgather``; every process must call it)."""
    from jaxmarl_lab.sweep import _host

    return jax.tree.map(_host, tree)


def layout(x: jax.Array) -> np.ndarray:
    """``[n, 2]``: the ``(process index, device id)`` that holds each row of ``x`` (the runs of a sweep)."""
    owner = np.full((x.shape[0], 2), -1, np.int64)
    for device, index in x.sharding.devices_indices_map(x.shape).items():
        owner[index[0]] = (device.process_index, device.id)
    return owner


def save(path: str | Path, result: Any, params: Any, owner: np.ndarray) -> None:
    """A sweep's result in one ``.npz``: ``names``, ``points`` [P, len(names)], ``metric:NAME`` [P, S, U],
    ``param:PATH`` [P * S, ...] (host ``params``) and ``layout`` (:func:`layout`)."""
    arrays = {"names": np.asarray(json.dumps(result.names)), "points": np.asarray(result.points, np.float64),
              "layout": owner}
    arrays.update({f"metric:{k}": np.asarray(v) for k, v in result.metrics.items()})
    arrays.update({f"param:{jax.tree_util.keystr(p)}": np.asarray(v)
                   for p, v in jax.tree_util.tree_flatten_with_path(params)[0]})
    with open(path, "wb") as f:  # np.savez would append ".npz" to another suffix
        np.savez(f, **arrays)


def load(path: str | Path) -> dict[str, Any]:
    """What :func:`save` wrote: ``{"names", "points", "layout", "metrics": {..}, "params": {..}}``."""
    with np.load(path) as z:
        out: dict[str, Any] = {"names": tuple(json.loads(str(z["names"]))), "points": z["points"],
                               "layout": z["layout"], "metrics": {}, "params": {}}
        for k in z.files:
            kind, _, name = k.partition(":")
            if kind in ("metric", "param"):
                out[kind + "s"][name] = z[k]
    return out


def _grid(items: Sequence[str] | None) -> dict[str, list[float]]:
    grid: dict[str, list[float]] = {}
    for item in items or []:
        name, sep, values = item.partition("=")
        if not sep or not values:
            raise ValueError(f"--grid {item!r} is not of the form name=v1,v2,...")
        grid[name.strip()] = [float(v) for v in values.split(",")]
    return grid


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m jaxmarl_lab.distributed", description=__doc__.split("\n")[0])
    ap.add_argument("--coordinator", help="host:port of process 0 (omit: one process)")
    ap.add_argument("--num-processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    ap.add_argument("--cpu-devices", type=int, help="CPU devices per process (CPU backend)")
    ap.add_argument("--timeout", type=int, default=300, help="seconds to wait for the other processes")
    ap.add_argument("--env", required=True)
    ap.add_argument("--algo", required=True)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--base-seed", type=int, default=0)
    ap.add_argument("--grid", action="append", metavar="NAME=V1,V2,...", help="a swept hyperparameter (repeatable)")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="learner option (repeatable)")
    ap.add_argument("--env-set", action="append", metavar="KEY=VALUE", help="world option (repeatable)")
    ap.add_argument("--out", type=Path, help=".npz written by process 0 (save)")
    args = ap.parse_args(argv)
    grid = _grid(args.grid)
    try:
        initialize(args.coordinator, args.num_processes, args.process_id, args.cpu_devices, args.timeout)
    except Exception as e:  # the tests tell an unavailable jax.distributed from a failure by this line
        raise SystemExit(f"jax.distributed.initialize failed: {type(e).__name__}: {e}") from e

    import envs_jax  # after initialize: nothing may touch a backend before it
    from jaxmarl_lab.config import learner_config, parse_overrides
    from jaxmarl_lab.learners import make_train
    from jaxmarl_lab.sweep import sweep

    env = envs_jax.make(args.env, **parse_overrides(args.env_set))
    trainer = make_train(learner_config(args.env, args.algo, parse_overrides(args.set)), env)
    result = sweep(trainer, seeds=args.seeds, grid=grid, base_seed=args.base_seed)
    params = gather(result.state.params)
    owner = layout(jax.tree.leaves(result.state.params)[0])
    me = jax.process_index()
    summary = {"process": me, "processes": jax.process_count(), "devices": jax.device_count(),
               "local_devices": jax.local_device_count(), "runs": len(owner),
               "my_runs": int((owner[:, 0] == me).sum()),
               "final_return": result.metrics["return"][..., -1].mean(axis=1).tolist()
               if "return" in result.metrics else None}
    print(json.dumps(summary), file=sys.stderr, flush=True)
    if args.out is not None and me == 0:
        save(args.out, result, params, owner)
    if args.coordinator is not None:
        jax.distributed.shutdown()
    return summary


if __name__ == "__main__":
    main()

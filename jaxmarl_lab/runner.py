"""Run a :class:`Trainer` for many seeds: in jitted chunks with a host loop, or in one call.

:class:`Trainer` is the learner protocol (:mod:`jaxmarl_lab.learners.protocol`); the runner uses only its
``num_updates``, ``steps_per_update``, ``init(key)`` and ``update(state)``, so any object with those runs.

Use: ``state, metrics = run(trainer, jax.random.split(jax.random.key(0), 8), chunk=50, out_dir="runs/x")``
(progress bar, per-seed metrics files, NaN guard, orbax checkpoints; ``resume=True`` continues a
killed run bitwise), or ``state, metrics = train_in_one_call(trainer, keys)`` (the whole sweep as
one jitted call, same numbers). ``shard_seeds(tree, seed_mesh(S))`` puts a seed-batched pytree on
the devices the way both paths do.

The seed axis is sharded over the devices (``jax.devices()`` unless given) with a 1-D mesh named
``"seed"`` when the number of seeds divides evenly; otherwise everything runs on the default device.
"""

from __future__ import annotations

import json
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxmarl_lab import checkpoint
from jaxmarl_lab import logging as metrics_log
from jaxmarl_lab.learners.common import run_updates
from jaxmarl_lab.learners.protocol import Trainer

__all__ = ["Trainer", "run", "train_in_one_call", "seed_mesh", "seed_vmap", "seed_jit", "shard_seeds", "check_metrics"]

Callback = Callable[[int, dict[str, np.ndarray], Any], None]


# ----------------------------------------------------------------------------------------------- devices


def seed_mesh(num_seeds: int, devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A 1-D ``"seed"`` mesh over ``devices`` (default: all), or None when ``num_seeds`` does not divide."""
    devices = list(jax.devices() if devices is None else devices)
    if num_seeds % len(devices):
        if len(devices) > 1:
            warnings.warn(
                f"{num_seeds} seeds do not divide over {len(devices)} devices: running unsharded on one device",
                stacklevel=2,
            )
        return None
    return Mesh(np.asarray(devices), ("seed",))


def seed_vmap(fn: Callable, mesh: Mesh | None) -> Callable:
    """``jax.vmap(fn)`` over the leading seed axis of every argument and output; on a ``"seed"`` mesh
    each device runs its own seeds (``shard_map``), with no traffic between the devices.

    Why not a ``jit`` with sharded inputs: its partitioner gathers the seed axis for some ops
    (``top_k``) and all-reduces the condition of every vmapped ``while_loop``, so the devices
    wait for each other several times per env-step (measured on pursuit's learners).
    """
    f = jax.vmap(fn)
    if mesh is None:
        return f
    spec = PartitionSpec("seed")
    return jax.shard_map(f, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def _seed_sharding(mesh: Mesh | None) -> NamedSharding | None:
    return None if mesh is None else NamedSharding(mesh, PartitionSpec("seed"))


def seed_jit(fn: Callable, mesh: Mesh | None, **kw: Any) -> Callable:
    """``jax.jit`` of :func:`seed_vmap` with every input and output split over ``mesh``'s seeds (``kw``: jit's)."""
    sharding = _seed_sharding(mesh)
    if sharding is not None:
        kw = dict(in_shardings=sharding, out_shardings=sharding, **kw)
    return jax.jit(seed_vmap(fn, mesh), **kw)


def shard_seeds(tree: Any, mesh: Mesh | None) -> Any:
    """Place every leaf of a seed-batched pytree (leading axis S) split over ``mesh``'s ``"seed"`` axis.

    ``mesh=None`` returns the tree unchanged.
    """
    sharding = _seed_sharding(mesh)
    return tree if sharding is None else jax.device_put(tree, sharding)


# ----------------------------------------------------------------------------------------------- guards


def check_metrics(metrics: Mapping[str, np.ndarray], first_update: int, names: Sequence[str] | None = None) -> None:
    """Raise FloatingPointError naming the first update (1-based) and seed where a metric is NaN/inf.

    ``metrics`` are ``{name: [S, K]}`` for updates ``first_update .. first_update+K-1``; ``names``
    restricts the check (default: every metric).
    """
    first = None
    for name in sorted(metrics) if names is None else names:
        if name not in metrics:
            continue
        a = np.asarray(metrics[name])
        if not np.issubdtype(a.dtype, np.inexact):
            continue
        bad = ~np.isfinite(a)
        if bad.any():
            seeds, cols = np.nonzero(bad)
            j = int(cols.min())
            seed = int(seeds[cols == j].min())
            if first is None or j < first[0]:
                first = (j, seed, name, a[seed, j], sorted({int(s) for s in seeds[cols == j]}))
    if first is not None:
        j, seed, name, value, all_seeds = first
        raise FloatingPointError(
            f"non-finite metric {name!r} = {value} at update {first_update + j} (seed {seed}; "
            f"seeds with a non-finite metric at that update: {all_seeds})"
        )


def _nan_leaves(state: Any) -> jax.Array:
    """[n_inexact_leaves, S] bool: which seeds have a NaN in which floating leaf."""
    leaves = [x for x in jax.tree.leaves(state) if jnp.issubdtype(x.dtype, jnp.inexact)]
    if not leaves:
        return jnp.zeros((0,), bool)
    return jnp.stack([jnp.isnan(x.reshape(x.shape[0], -1)).any(axis=1) for x in leaves])


def _check_state(nan: np.ndarray, state: Any, updates_done: int) -> None:
    if nan.size and nan.any():
        paths = [
            jax.tree_util.keystr(p)
            for p, x in jax.tree_util.tree_flatten_with_path(state)[0]
            if jnp.issubdtype(x.dtype, jnp.inexact)
        ]
        leaf, seed = (int(i[0]) for i in np.nonzero(nan))
        raise FloatingPointError(f"NaN in state leaf {paths[leaf]} of seed {seed} after update {updates_done}")


def _guard_names(nan_guard: bool | Sequence[str]) -> Sequence[str] | None:
    return None if nan_guard is True else list(nan_guard)


# ----------------------------------------------------------------------------------------------- compiled pieces


_COMPILED: OrderedDict[tuple, Callable] = OrderedDict()


def _cached(build: Callable[..., Callable], *args: Any) -> Callable:
    """``build(*args)``, memoised on equal (hashable) arguments, so equal trainers reuse compilations."""
    key = (build, *args)
    try:
        hash(key)
    except TypeError:
        return build(*args)
    if key not in _COMPILED:
        _COMPILED[key] = build(*args)
        if len(_COMPILED) > 16:
            _COMPILED.popitem(last=False)
    _COMPILED.move_to_end(key)
    return _COMPILED[key]


def _scan(trainer: Trainer, length: int) -> Callable[[Any], tuple[Any, dict]]:
    def one_seed(state: Any) -> tuple[Any, dict]:
        return run_updates(trainer, state, length)

    return one_seed


def _mesh_of(sharding: NamedSharding | None) -> Mesh | None:
    return None if sharding is None else sharding.mesh


def _chunk_fn(trainer: Trainer, length: int, sharding: NamedSharding | None) -> Callable:
    scan = seed_vmap(_scan(trainer, length), _mesh_of(sharding))

    def chunk(state: Any) -> tuple[Any, dict, jax.Array]:
        state, metrics = scan(state)
        return state, metrics, _nan_leaves(state)

    return _jit3(chunk, sharding, donate_argnums=0)


def _jit3(fn: Callable, sharding: NamedSharding | None, **kw: Any) -> Callable:
    """jit of ``seed-batched input -> (state, metrics, nan flags)`` with the seed axis sharded."""
    if sharding is None:
        return jax.jit(fn, **kw)
    replicated = NamedSharding(sharding.mesh, PartitionSpec())
    return jax.jit(fn, in_shardings=(sharding,), out_shardings=(sharding, sharding, replicated), **kw)


def _init_fn(trainer: Trainer, sharding: NamedSharding | None) -> Callable:
    return seed_jit(trainer.init, _mesh_of(sharding))


def _one_call_fn(trainer: Trainer, sharding: NamedSharding | None) -> Callable:
    init = seed_vmap(trainer.init, _mesh_of(sharding))
    scan = seed_vmap(_scan(trainer, trainer.num_updates), _mesh_of(sharding))

    def one_call(keys: jax.Array) -> tuple[Any, dict, jax.Array]:
        # init and the update scan are vmapped APART, as in run(): under ONE vmap of
        # ``scan(init(k))`` the leaves that init makes alike for every seed (hyperparameters,
        # optimiser and update counters, buffer indices) stay unbatched scalars in the scan's
        # carry, the update loop becomes another XLA program than run()'s chunks (where every
        # leaf is [S]) and XLA:CPU computes it differently in the last bits. The barrier keeps
        # XLA from specialising the loop on init's values (run()'s chunks get them as inputs).
        state, metrics = scan(jax.lax.optimization_barrier(init(keys)))
        return state, metrics, _nan_leaves(state)

    return _jit3(one_call, sharding)


def _key_data(keys: jax.Array) -> np.ndarray:
    keys = jax.random.key_data(keys) if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) else keys
    return np.asarray(keys)


# ----------------------------------------------------------------------------------------------- one call


def train_in_one_call(
    trainer: Trainer,
    keys: jax.Array,
    *,
    devices: Sequence[jax.Device] | None = None,
    nan_guard: bool | Sequence[str] = True,
) -> tuple[Any, dict[str, np.ndarray]]:
    """The whole run of every seed in ONE jitted call: ``(state [S, ...], {name: [S, num_updates]})``.

    Sharded over the seed axis like :func:`run`, and gives the same numbers.
    """
    mesh = seed_mesh(keys.shape[0], devices)
    sharding = _seed_sharding(mesh)
    state, metrics, nan = _cached(_one_call_fn, trainer, sharding)(shard_seeds(keys, mesh))
    metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    if nan_guard is not False:
        check_metrics(metrics, 1, _guard_names(nan_guard))
        _check_state(np.asarray(nan), state, trainer.num_updates)
    return state, metrics


# ----------------------------------------------------------------------------------------------- chunked run


class _Progress:
    """A rich progress bar: updates done/total, env-steps/s (after the first, compiling, chunk), ETA."""

    def __init__(self, enabled: bool, total: int, done: int, steps_per_update_all_seeds: int) -> None:
        self.enabled = enabled
        self.steps = steps_per_update_all_seeds
        self.start_done = done
        self.t0 = time.perf_counter()
        self.warm: tuple[float, int] | None = None  # (time, done) at the end of the first chunk
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("updates"),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
        )
        self.task = self.bar.add_task("train", total=total, completed=done, rate="compiling")
        self.bar.start()

    def update(self, done: int) -> float:
        """Record ``done`` updates; returns the env-steps/s so far (0 before a rate is known)."""
        now = time.perf_counter()
        if self.warm is None:
            self.warm = (now, done)
            t, d = self.t0, self.start_done
        else:
            t, d = self.warm
        rate = self.steps * (done - d) / max(now - t, 1e-9)
        if self.enabled:
            self.bar.update(self.task, completed=done, rate=f"{rate:,.0f} env-steps/s")
        return rate

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()


def _normalise_config(config: dict | None) -> dict:
    try:
        return json.loads(json.dumps(config or {}))
    except TypeError as e:
        raise TypeError(f"config must be JSON-serialisable to go into checkpoints: {e}") from None


def _check_resume(meta: dict, seeds: np.ndarray, config: dict, directory: Path) -> None:
    saved = np.asarray(meta.get("seeds"), dtype=seeds.dtype)
    if saved.shape != seeds.shape or not np.array_equal(saved, seeds):
        raise ValueError(f"cannot resume {directory}: the checkpoint was written for other seed keys")
    if meta.get("config", {}) != config:
        old = meta.get("config", {})
        diff = sorted(k for k in {*old, *config} if old.get(k, "<missing>") != config.get(k, "<missing>"))
        raise ValueError(f"cannot resume {directory}: config differs from the checkpoint's in {diff}")


def run(
    trainer: Trainer,
    keys: jax.Array,
    *,
    chunk: int,
    out_dir: str | Path | None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    config: dict | None = None,
    devices: Sequence[jax.Device] | None = None,
    max_to_keep: int | None = 3,
    nan_guard: bool | Sequence[str] = True,
    callback: Callback | None = None,
) -> tuple[Any, dict[str, np.ndarray]]:
    """Train every seed of ``keys`` [S] in jitted chunks of ``chunk`` updates; ``(final state, {name: [S, N]})``.

    With ``out_dir``: per-seed metrics files ``metrics_seed{i}.csv/.jsonl`` and orbax checkpoints under
    ``out_dir/checkpoints`` every ``checkpoint_every`` chunks and at the end (``max_to_keep`` newest kept).
    ``resume=True`` continues from the latest checkpoint there (or starts when there is none); without it
    an ``out_dir`` that already holds a run is refused. ``nan_guard`` checks every metric (True), the
    named ones, or nothing (False), and NaNs in floating state leaves, raising FloatingPointError.
    ``callback(updates_done, chunk_metrics, state)`` runs after each chunk; ``state`` is only valid during
    the call (its buffers are donated to the next chunk).
    """
    if chunk < 1 or checkpoint_every < 1:
        raise ValueError(f"chunk ({chunk}) and checkpoint_every ({checkpoint_every}) must be >= 1")
    if resume and out_dir is None:
        raise ValueError("resume=True needs the out_dir of the run to resume")
    num_updates, num_seeds = int(trainer.num_updates), int(keys.shape[0])
    config = _normalise_config(config)
    seeds = _key_data(keys)
    mesh = seed_mesh(num_seeds, devices)
    sharding = _seed_sharding(mesh)
    keys = shard_seeds(keys, mesh)
    init = _cached(_init_fn, trainer, sharding)

    out = Path(out_dir) if out_dir is not None else None
    ckpt_dir = out / "checkpoints" if out is not None else None
    writer = metrics_log.MetricsWriter(out, num_seeds, trainer.steps_per_update) if out is not None else None
    done, chunks_done, history = 0, 0, {}
    state = None
    if out is not None:
        step = checkpoint.latest_step(ckpt_dir)
        files = sorted(out.glob("metrics_seed*"))
        if not resume and (step is not None or files):
            raise FileExistsError(
                f"{out} already holds a run ({'checkpoint step ' + str(step) if step is not None else files[0].name});"
                " pass resume=True to continue it, or use another directory"
            )
        if step is not None:
            like = jax.eval_shape(init, keys)
            if sharding is not None:
                like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), like)
            state, meta = checkpoint.restore(ckpt_dir, step, like=like)
            _check_resume(meta, seeds, config, out)
            done, chunks_done = int(meta["updates_done"]), int(meta["chunk"])
            if meta.get("chunk_size", chunk) != chunk:
                warnings.warn(
                    f"resuming {out} with chunk={chunk}, it ran with chunk={meta['chunk_size']}: "
                    "the result may differ in the last bits from an uninterrupted run",
                    stacklevel=2,
                )
            if done > num_updates:
                raise ValueError(f"checkpoint in {out} has {done} updates done, more than num_updates={num_updates}")
        metrics_log.truncate(out, done)
        history = metrics_log.read_metrics(out, num_seeds) if done else {}
    if state is None:
        state = init(keys)

    fns: dict[int, Callable] = {}
    chunks: list[dict[str, np.ndarray]] = []
    bar = _Progress(progress, num_updates, done, trainer.steps_per_update * num_seeds)

    def save() -> None:
        meta = dict(
            chunk=chunks_done, updates_done=done, num_updates=num_updates, chunk_size=chunk,
            num_seeds=num_seeds, seeds=seeds.tolist(), config=config,
        )  # fmt: skip
        writer.sync()
        checkpoint.save(ckpt_dir, done, state, meta, max_to_keep=max_to_keep)

    try:
        while done < num_updates:
            length = min(chunk, num_updates - done)
            if length not in fns:
                fns[length] = _cached(_chunk_fn, trainer, length, sharding)
            state, metrics, nan = fns[length](state)
            metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
            if writer is not None:
                writer.append(done + 1, metrics)
            if nan_guard is not False:
                check_metrics(metrics, done + 1, _guard_names(nan_guard))
                _check_state(np.asarray(nan), state, done + length)
            chunks.append(metrics)
            done += length
            chunks_done += 1
            bar.update(done)
            if ckpt_dir is not None and (chunks_done % checkpoint_every == 0 or done == num_updates):
                save()
            if callback is not None:
                callback(done, metrics, state)
    finally:
        bar.close()

    new = {k: np.concatenate([c[k] for c in chunks], axis=1) for k in chunks[0]} if chunks else {}
    if history and new:
        if sorted(history) != sorted(new):
            raise ValueError(f"metrics of {out} were {sorted(history)}, the trainer now gives {sorted(new)}")
        history = {k: np.concatenate([history[k].astype(new[k].dtype), new[k]], axis=1) for k in new}
    else:
        history = history or new
    return state, history

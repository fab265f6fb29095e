"""The compiled programs of an experiment: every seed's training in one call, greedy evaluation, a GIF episode.

Programs are lowered on the calling thread and compiled on two threads at once (:class:`Compiler`:
XLA compiles outside the GIL, so on 2 cores two programs compile in about the time of one). A
training program runs ``lax.scan`` over the trainer's ``update`` from its ``init`` for every seed
under :func:`jaxmarl_lab.runner.seed_jit` (the seed axis split over the host devices) and returns
only the parameters and the metrics, not the replay buffers. While it runs, a host callback every
1% of the updates feeds a progress bar (updates, env-steps/s, ETA); the callback reads only the
update counter, so the numbers are those of ``trainer.train``. JAX does not keep programs with host
callbacks in its persistent cache: ``progress=False`` gives a cacheable program.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxmarl_lab.learners.common import run_updates
from jaxmarl_lab.learners.evaluate import trainer_episodes
from jaxmarl_lab.runner import check_metrics, seed_jit, seed_mesh, shard_seeds
from jaxmarl_lab.sweep import seed_keys

__all__ = ["Compiler", "Progress", "abstract_params", "compile_now", "enable_cache", "eval_program", "evaluate", "play",
           "run_eval", "run_training", "snapshot_updates", "train_program", "train_seeds"]


def mesh_for(n: int) -> Mesh | None:
    """A ``"seed"`` mesh over every device when ``n`` splits evenly over them, else over the first one."""
    devices = jax.devices()
    return seed_mesh(n, devices if n % len(devices) == 0 else devices[:1])


def enable_cache(directory: Path) -> None:
    """Keep compiled XLA programs in ``directory``: a rerun with the same settings skips most compiling."""
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# XLA:CPU compiler options for programs that run briefly (smoke profiles): XLA's fast-compile preset, LLVM at -O0
# without its expensive passes, no fusion emitters, one LLVM module (no parallel codegen split) and the plain
# scheduler: a fraction of the default compile time, several times slower code (the suite's flags too; timings: README)
FAST_COMPILE = {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE", "xla_backend_optimization_level": 0,
                "xla_llvm_disable_expensive_passes": True, "xla_cpu_use_fusion_emitters": False,
                "xla_cpu_parallel_codegen_split_count": 1, "xla_cpu_enable_concurrency_optimized_scheduler": False}


class Compiler:
    """Lowers jitted programs on the calling thread and compiles them on ``workers`` threads at once.

    ``fast=True`` compiles with :data:`FAST_COMPILE` (a fraction of the compile time, several times slower
    code: for tiny runs).
    """

    def __init__(self, fast: bool = False, workers: int = 2) -> None:
        self.options = FAST_COMPILE if fast else None
        self.pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="xla-compile")
        self.compile_s = 0.0  # summed over programs (thread time)
        self._lock = threading.Lock()

    def submit(self, fn: Any, *args: Any) -> Future:
        """Lower ``fn`` on ``args`` (arrays or ``ShapeDtypeStruct``s) now; the future gives ``(compiled, seconds)``."""
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        t_lower = time.perf_counter() - t0

        def work() -> tuple[Any, float]:
            t1 = time.perf_counter()
            compiled = lowered.compile(compiler_options=self.options)
            seconds = t_lower + time.perf_counter() - t1
            with self._lock:
                self.compile_s += seconds
            return compiled, seconds

        return self.pool.submit(work)

    def close(self) -> None:
        """Stop the worker threads (programs not yet compiled are dropped)."""
        self.pool.shutdown(wait=True, cancel_futures=True)


def compile_now(fn: Any, args: tuple, fast_compile: bool = False) -> tuple[Any, float]:
    """Lower and compile ``fn`` on ``args`` now (:class:`Compiler`, one worker): ``(compiled, seconds)``."""
    compiler = Compiler(fast_compile, workers=1)
    try:
        return compiler.submit(fn, *args).result()
    finally:
        compiler.close()


class Progress:
    """Updates done by a running training program, as reported by its host callback (thread-safe)."""

    def __init__(self) -> None:
        self.done = 0
        self._lock = threading.Lock()

    def __call__(self, update: Any) -> None:
        with self._lock:
            self.done = max(self.done, int(update) + 1)

    def reset(self) -> None:
        with self._lock:
            self.done = 0


_ABSTRACT: dict[int, tuple[Any, Any]] = {}


def abstract_params(trainer: Any) -> Any:
    """``jax.ShapeDtypeStruct`` of every parameter of ONE seed's ``trainer.init`` (traced, not run; memoised)."""
    hit = _ABSTRACT.get(id(trainer))
    if hit is None or hit[0] is not trainer:
        hit = _ABSTRACT[id(trainer)] = (trainer, jax.eval_shape(lambda k: trainer.init(k).params, jax.random.key(0)))
    return hit[1]


def snapshot_updates(trainer: Any, checkpoints: int) -> list[int]:
    """The updates after which :func:`train_program` keeps the parameters: ``checkpoints`` evenly spaced ones
    (at most one per update), the last at or before the end."""
    n = int(trainer.num_updates)
    c = min(checkpoints, n)
    return [(i + 1) * (n // c) for i in range(c)] if c else []


def train_program(trainer: Any, seeds: int, base_seed: int = 0, progress: Progress | None = None,
                  checkpoints: int = 0) -> tuple[Any, jax.Array]:
    """``(jitted fn, seed keys)``: seeds ``base_seed ..`` of the whole run in ONE call -> ``(params, metrics,
    snapshots)``; ``snapshots`` (``checkpoints`` > 0) are the parameters after each of
    :func:`snapshot_updates` (``[seeds, checkpoints, ...]``), else None."""
    mesh = mesh_for(seeds)
    n = int(trainer.num_updates)
    at = snapshot_updates(trainer, checkpoints)

    def one(key: jax.Array) -> tuple[Any, dict, Any]:
        if at:
            state, metrics, snaps = run_updates(trainer, trainer.init(key), n, progress, len(at))
            return state.params, metrics, snaps
        if progress is None:
            state, metrics = trainer.train(key)
        else:
            state, metrics = run_updates(trainer, trainer.init(key), n, progress)
        return state.params, metrics, None

    return seed_jit(one, mesh), shard_seeds(seed_keys(seeds, base_seed), mesh)


def _wait(run: Any, progress: Progress | None, total: int, show: Any) -> Any:
    """``run()``'s computed result, calling ``show(done, total)`` twice a second meanwhile. The program runs on a
    worker thread: on one CPU device XLA may run it inside the dispatching call, which returns only at the end."""
    if show is None or progress is None:
        return jax.block_until_ready(run())
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(lambda: jax.block_until_ready(run()))
        while not future.done():
            show(progress.done, total)
            time.sleep(0.5)
        return future.result()


def run_training(compiled: Any, keys: jax.Array, trainer: Any, progress: Progress | None = None,
                 show: Any = None) -> tuple[Any, dict[str, np.ndarray], dict, Any]:
    """Run a compiled :func:`train_program`: host ``(params [S, ...], {metric: [S, updates]}, timing, snapshots
    [S, checkpoints, ...] or None)``.

    ``show(done, total)`` is called while it runs (with the ``progress`` the program was built with).
    Raises ``FloatingPointError`` naming the first update with a non-finite metric.
    """
    if progress is not None:
        progress.reset()
    t0 = time.perf_counter()
    out = _wait(lambda: compiled(keys), progress, int(trainer.num_updates), show)
    t_train = time.perf_counter() - t0
    params, metrics, snaps = jax.device_get(out)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    check_metrics(metrics, 1)
    steps = int(keys.shape[0]) * int(trainer.num_updates) * int(trainer.steps_per_update)
    timing = {"train_s": t_train, "env_steps": steps, "env_steps_per_s": steps / max(t_train, 1e-9)}
    return params, metrics, timing, snaps


def train_seeds(trainer: Any, seeds: int, fast_compile: bool = False,
                base_seed: int = 0) -> tuple[Any, dict[str, np.ndarray], dict[str, float]]:
    """Compile and run :func:`train_program` now: ``(params, metrics, {compile_s, train_s, env_steps, ...})``."""
    fn, keys = train_program(trainer, seeds, base_seed)
    compiled, t_compile = compile_now(fn, (keys,), fast_compile)
    params, metrics, timing, _ = run_training(compiled, keys, trainer)
    return params, metrics, {"compile_s": t_compile, **timing}


def eval_program(trainer: Any, env: Any, episodes: int, models: int,
                 per_episode: bool = False) -> tuple[Any, tuple]:
    """``(jitted fn, abstract args)``: greedy mean per-agent return ``[M]`` of M stacked models on ``env``
    (``per_episode``: every episode's return and world metrics, ``{"return": [M, episodes], metric: [M,
    episodes], ...}``, :func:`~jaxmarl_lab.learners.evaluate.trainer_episodes`)."""
    if per_episode:
        def program(p, k):
            return trainer_episodes(trainer, p, k, episodes, env)
    else:
        def program(p, k):
            return trainer.greedy_returns(p, k, episodes, env).mean()
    fn = seed_jit(program, mesh_for(models))
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct((models, *x.shape), x.dtype), abstract_params(trainer))
    keys = jax.eval_shape(lambda: jax.vmap(jax.random.key)(jnp.zeros(models, jnp.int32)))
    return fn, (params, keys)


def run_eval(compiled: Any, params: Any, seed: int) -> tuple[Any, float]:
    """Run a compiled :func:`eval_program` on stacked host params; every model plays the SAME test episodes."""
    m = int(jax.tree.leaves(params)[0].shape[0])
    mesh = mesh_for(m)
    args = (shard_seeds(params, mesh), shard_seeds(jax.vmap(jax.random.key)(jnp.full(m, seed)), mesh))
    t0 = time.perf_counter()
    out = jax.tree.map(np.asarray, jax.block_until_ready(compiled(*args)))
    return out, time.perf_counter() - t0


def evaluate(trainer: Any, params: Any, env: Any, episodes: int, seed: int, fast_compile: bool = False,
             per_episode: bool = False) -> tuple[Any, dict[str, float]]:
    """Compile and run :func:`eval_program` now: ``(returns [M] or per_episode's dict, {compile_s, eval_s})``."""
    m = int(jax.tree.leaves(params)[0].shape[0])
    fn, args = eval_program(trainer, env, episodes, m, per_episode)
    compiled, t_compile = compile_now(fn, args, fast_compile)
    out, t_eval = run_eval(compiled, params, seed)
    return out, {"compile_s": t_compile, "eval_s": t_eval}


def stack(trees: Sequence[Any]) -> Any:
    """Concatenate seed-batched pytrees along the seed axis."""
    return jax.tree.map(lambda *x: np.concatenate(x, 0), *trees)


def index(tree: Any, i: int) -> Any:
    """Seed ``i`` of a seed-batched pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def play(trainer: Any, params: Any, env: Any, key: jax.Array, steps: int, fast_compile: bool = False) -> list[Any]:
    """World states of one greedy episode of ``params`` on ``env`` (reset state first), at most ``steps`` steps.

    Recurrent learners carry their state (``trainer.initial_carry``) from step to step.
    """

    def step(key, state, ts, carry, first):
        k_act, k_env = jax.random.split(key)
        batch = jax.tree.map(lambda x: x[None], ts)
        action, carry = trainer.act(params, batch, k_act, carry, first[None], greedy=True)
        state, ts = env.step(k_env, state, jax.tree.map(lambda a: a[0], action))  # any action spec's tree
        return state, ts, carry

    k_reset, key = jax.random.split(key)
    state, ts = jax.jit(env.reset)(k_reset)
    carry, states = trainer.initial_carry((1, env.n_max)), [state]
    keys = jax.random.split(key, steps)
    options = FAST_COMPILE if fast_compile else None
    compiled, signature = None, None
    for i in range(steps):
        args = (keys[i], state, ts, carry, jnp.asarray(i == 0))
        sig = jax.tree.structure(args), [(x.shape, x.dtype) for x in jax.tree.leaves(args)]
        if sig != signature:  # the reset's time step may differ in types from a step's
            compiled, signature = jax.jit(step).lower(*args).compile(compiler_options=options), sig
        state, ts, carry = compiled(*args)
        states.append(state)
        if bool(ts.done):
            break
    return states

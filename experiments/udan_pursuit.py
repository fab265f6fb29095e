"""Table II of the GCTDE-UDAN paper on Cooperative Pursuit: baselines on fixed wolf counts, UDAN on 8-20.

    python -m experiments.udan_pursuit                    # full: the paper's budget, ~1400 episodes per run
    python -m experiments.udan_pursuit --profile fast     # a first look (same world, a few hundred episodes)
    python -m experiments.udan_pursuit --profile smoke    # CI: tiny world and budget, checks the pipeline
    python -m experiments.udan_pursuit --estimate         # time short runs, extrapolate the profile, exit
    make exp-pursuit                                      # = full; FAST=1 make exp-pursuit = fast

Killed or interrupted? Run the same command again: the finished runs are reused, the rest is trained.

DQN, VDN, QMIX and COMA are trained on 10, 15 and 20 wolves (``envs_jax.make("pursuit",
n_wolves=c, n_max=20)``), GCTDE-UDAN on 8-20 wolves drawn per episode. The seeds of one
(algorithm, count) train in ONE jitted call (``jax.vmap(trainer.train)``, the seed axis split
over the host devices). Every training and evaluation program is compiled first, two at a time
(XLA compiles outside the GIL), so compile time and env-steps/s are reported apart; the command
line keeps compiled programs in JAX's persistent cache (``experiments/results/.jax_cache``,
``--no-cache`` to turn off), so a rerun with the same settings skips most of its compile phase.
Every seed's greedy policy is evaluated with ``trainer.greedy_returns`` on the same test episodes
with 8-20 wolves (the paper's test) and, where the parameters allow it, on 25 and 30
wolves (generalisation). ``greedy_returns`` gives the mean per-agent episode return: the paper's
"average per-wolf episode reward".

Resuming: each (algorithm, training setting) run is saved under ``<out>/runs/<algo>_<setting>/``
as soon as it has trained and been evaluated (``run.json``: its config, schedule, timings,
per-seed test returns and skipped tests; ``results.csv`` and ``curves.csv``: its rows of the
experiment's files; ``metrics.npz``: its training metrics; ``params.npz``: every seed's
parameters, for the GIF), written to a temporary directory and then renamed, so a killed
experiment loses at most the run in progress. On start, every saved run whose config (profile,
world overrides, learner config, seeds, test episodes and settings) equals what this command would
run is reused ("reused" on its console line) and the rest is trained; the tables, curves, CSV and
GIF are built from all of them, saved runs outside ``--algos``/``--counts`` included (``--algos
qmix`` then ``--algos udan`` gives the full table; ``--set`` is compared as if their algorithm had
been asked for). A saved run that differs only in its test settings (``--episodes``, the
profile's tests) keeps its training and is evaluated again ("evaluating again" on the console;
``run.json`` records what changed under ``retested``); any other difference is an error naming the
run and the differing keys; ``--fresh`` discards the saved runs. The last console line gives this
invocation's wall time and the sum of the runs' recorded times (each run's share of its compile
phase, its training and its evaluation) plus the GIF: the experiment's time when it was run in pieces.

Choices (all in ``config.json``):

* one network shape per algorithm: the training worlds have ``n_max=20`` wolf slots. The
  baselines' parameters depend on ``n_max`` (one-hot agent ids; QMIX's mixer and COMA's critic
  are sized by it), so they are tested on 25/30 wolves only if their parameter shapes do not
  change with ``n_max``; training them all on ``n_max=30`` would cost 1.3-1.6x (measured: QMIX
  1.27-1.55x, COMA 1.38x CPU time), over the 25% this experiment allows. GCTDE-UDAN is trained
  on ``n_max=20`` if its parameters do not depend on ``n_max`` and on ``n_max=30`` otherwise,
  so it is always tested on 25 and 30 wolves;
* 2 seeds per run in the full profile (``--seeds [ALGO:]N`` changes it, for every algorithm or
  one): an even number splits over the 2 host devices (3 would run on one device at about half
  the speed), and 4 of everything would take ~80 minutes. A saved run of fewer seeds trains
  only the missing ones (``--seeds udan:4`` after a full run adds GCTDE-UDAN's seeds 2-3).
  The runs call ``trainer.train`` under ``jax.vmap`` like
  :func:`jaxmarl_lab.runner.train_in_one_call`, but compiled ahead of time (separate compile and
  training times, compiles in parallel) and returning only parameters and metrics, not the
  ~400 MB replay buffer of every seed;
* the budget is in env-steps (summed over the parallel envs); an "episode" on the x axes is
  ``max_steps`` (300) env-steps, so the full profile's 420,000 env-steps are 1,400 episodes;
* the value learners (DQN/VDN/QMIX) run 8 envs x 30 steps per update, i.e. 1.25 updates per
  episode of experience, each four gradient steps on 64 transitions (with one step on 32 nothing
  learns to hunt), with the target copied every 67 updates (the pursuit preset's 200 updates of
  80 env-steps); COMA keeps its preset (16 envs x 30 steps, 0.625 updates per episode) with a
  32-unit critic (its per-agent first layer is most of COMA's cost: 64 units would take the
  estimate past the hour); GCTDE-UDAN gets the value learners' schedule and MLP torso (8 envs x 30
  steps, 1.25 updates per episode), each update eight gradient steps on 8 stored 30-step
  sequences (the fast profile: four; with 16 envs, half the gradient steps per episode, it never
  learned to hunt; with four in the full profile it is under-trained and trails DQN).
  Every run's updates per episode are printed and written; ``--set [algo:]key=value``
  changes any of them;
* the learning curves plot each update's training return metric (mean per-agent return of the
  episodes that ended in that update, the last one carried over otherwise), averaged over seeds
  with the spread over seeds shaded;
* the GIF shows the greedy policy of the best model (highest mean 8-20 test return, its best seed)
  on one 8-20-wolf test episode.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import inspect
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from rich.console import Console
from rich.table import Table

import envs_jax
from jaxmarl_lab.config import learner_config, parse_overrides
from jaxmarl_lab.learners import algorithms, config_class, make_train
from jaxmarl_lab.runner import check_metrics, seed_jit, seed_mesh, shard_seeds
from jaxmarl_lab.sweep import seed_keys

# ----------------------------------------------------------------------------------------------- the paper

#: Table II of the paper: average per-wolf episode reward on 8-20 test wolves, by training count.
PAPER: dict[str, dict[str, float]] = {
    "dqn": {"10": 8.5, "15": 7.91, "20": 6.26},
    "coma": {"10": -0.71, "15": -0.68, "20": -0.73},
    "vdn": {"10": 7.5, "15": 14.32, "20": 3.03},
    "qmix": {"10": 43.98, "15": 46.18, "20": 34.35},
    "udan": {"8-20": 71.0},
}
NAMES = {"dqn": "DQN", "coma": "COMA", "vdn": "VDN", "qmix": "QMIX", "udan": "GCTDE-UDAN"}
BASELINES = ("dqn", "vdn", "qmix", "coma")
ALGOS = (*BASELINES, "udan")
TRAIN_COLUMNS = ("10", "15", "20", "8-20")  # Table II's columns: baselines' counts, then UDAN's range
N_MAX = 20  # wolf slots of the training worlds and of the 8-20 test
N_MAX_GEN = 30  # wolf slots of the 25- and 30-wolf tests
TESTS: dict[str, int | tuple[int, int]] = {"8-20": (8, 20), "25": 25, "30": 30}
_COST_ORDER = ("udan", "coma", "qmix", "vdn", "dqn")  # programs compile longest first (measured)
DEFAULT_OUT = Path("experiments/results/udan_pursuit")
DEFAULT_CACHE = Path("experiments/results/.jax_cache")
ESTIMATE_UPDATES = 16  # updates per algorithm timed by --estimate

# ----------------------------------------------------------------------------------------------- profiles

# 4 gradient steps on 64 transitions per update: with the preset's 1 step on 32 no value learner finds the
# hunt in 1,400 episodes (all greedy returns 0.00, measured); QMIX on 10 wolves, 2 seeds, 8-20 test, measured:
# 1 x 32 -> 0.00, 4 x 64 -> 32.7 +- 11.5 (2:50 per run), 8 x 64 -> 50.5 +- 1.8 (5:05 per run, over the budget
# for all nine value runs; `--set qmix:grad_steps=8` for QMIX alone)
_VALUE_FULL = dict(total_steps=420_000, num_envs=8, rollout_len=30, target_update=67, grad_steps=4, batch_size=64)
# GCTDE-UDAN: the value preset's schedule (exploration over 150k env-steps, learning from 5k, target copied
# every ~16k env-steps, MLP torso as every baseline's pursuit preset) with 8 envs x 30 steps per update
# and 8 stored sequences (240 transitions) per gradient step; its own defaults (CNN torso, 8 x 8 steps,
# 32 sequences) would take ~4.5 hours here (measured 2.5 s per update of 64 env-steps for 2 seeds).
# 8 gradient steps per update of 8 envs x 30 steps. With 16 envs (half the gradient steps per env-step) the greedy
# return stays 0.00 on 8-20, 25 and 30 wolves (1 or 4 steps, full runs). Measured on the 8-20 test, full budget, 2
# seeds unless said: 4 steps, 4 seeds 52.4 +- 6.5 (under-trained, 15:39 per 2 seeds under load); 6 steps 67.3 +- 5.2
# (18:29, whole profile 42:29), barely above DQN-15's 66.6; 8 steps 72.2 +- 2.5 (24:37, profile 48:02). The fast
# profile keeps 4 to stay under 3 minutes.
_UDAN_FULL = dict(total_steps=420_000, torso="mlp", num_envs=8, rollout_len=30, batch_size=8, target_update=67,
                  learning_starts=5_000, eps_steps=150_000, buffer_size=20_000, grad_steps=8)
_VALUE_FAST = dict(total_steps=48_000, num_envs=8, rollout_len=30, target_update=20, learning_starts=2_400,
                   eps_steps=18_000)
_VALUE_SMOKE = dict(total_steps=800, num_envs=4, rollout_len=25, target_update=2, learning_starts=100,
                    eps_steps=400, buffer_size=800, batch_size=16)


@dataclass(frozen=True)
class Profile:
    """One experiment size: budgets, seeds, counts, evaluation and the world/learner overrides."""

    name: str
    seeds: int  # per run; ``algo_seeds`` overrides it per algorithm
    counts: tuple[int, ...]  # the baselines' training wolf counts
    udan_wolves: tuple[int, int]  # GCTDE-UDAN's training range
    eval_episodes: int  # test episodes per model and test setting
    budget_s: float  # wall-time budget of the whole experiment
    gif_steps: int
    learner: dict[str, dict[str, Any]] = field(default_factory=dict)  # per algorithm; keys a config lacks are dropped
    world: dict[str, Any] = field(default_factory=dict)  # pursuit overrides (map_size, max_steps) on every world
    fast_compile: bool = False  # XLA backend optimisation level 0: half the compile time, slower code
    tests: tuple[str, ...] = tuple(TESTS)  # test settings (keys of TESTS); "8-20" is Table II's
    silent_test: bool = True  # also test communicating learners with every code 0 on 8-20 (~10 s per run)
    algo_seeds: dict[str, int] = field(default_factory=dict)  # seeds per run of these algorithms

    def seeds_of(self, algo: str) -> int:
        """Seeds per run of ``algo``."""
        return self.algo_seeds.get(algo, self.seeds)

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


PROFILES: dict[str, Profile] = {
    "full": Profile(
        name="full", seeds=2, counts=(10, 15, 20), udan_wolves=(8, 20), eval_episodes=128, budget_s=3600,
        gif_steps=300,
        learner={"dqn": _VALUE_FULL, "vdn": _VALUE_FULL, "qmix": _VALUE_FULL,
                 "coma": dict(total_steps=420_000, critic_hidden=32), "udan": _UDAN_FULL},
    ),
    "fast": Profile(
        name="fast", seeds=2, counts=(10,), udan_wolves=(8, 20), eval_episodes=16, budget_s=180, gif_steps=100,
        tests=("8-20",), silent_test=False,
        learner={"dqn": _VALUE_FAST, "vdn": _VALUE_FAST, "qmix": _VALUE_FAST,
                 "coma": dict(total_steps=24_000, critic_hidden=64),
                 "udan": dict(_UDAN_FULL, grad_steps=4, total_steps=9_600, target_update=5, learning_starts=960,
                              eps_steps=4_800)},
    ),
    "smoke": Profile(
        name="smoke", seeds=2, counts=(10,), udan_wolves=(8, 20), eval_episodes=2, budget_s=60, gif_steps=10,
        world=dict(map_size=40, max_steps=50), tests=("8-20", "30"),
        learner={"dqn": _VALUE_SMOKE, "vdn": _VALUE_SMOKE, "qmix": _VALUE_SMOKE,
                 "coma": dict(total_steps=200, num_envs=4, rollout_len=25, critic_hidden=16, hidden=16),
                 "udan": dict(_VALUE_SMOKE, torso="mlp", total_steps=160, rollout_len=10, buffer_size=400,
                              batch_size=4, hidden=16, group_size=2, max_groups=2)},  # smaller programs
        fast_compile=True,
    ),
}

# ----------------------------------------------------------------------------------------------- plan


@dataclass
class Run:
    """One (algorithm, training setting): every seed of it trains in one jitted call."""

    algo: str
    train: str  # "10", "15", "20" or "8-20"
    n_wolves: int | tuple[int, int]
    n_max: int
    config: Any = None
    trainer: Any = None
    seeds: int = 2  # seeds 0 .. seeds - 1
    base_seed: int = 0  # the first seed to train now: > 0 when a saved run of fewer seeds is extended
    params: Any = None  # host numpy pytree, leading axis seeds
    metrics: dict[str, np.ndarray] | None = None
    timing: dict[str, float] = field(default_factory=dict)
    status: str = "planned"
    results: list[dict] = field(default_factory=list)  # per seed and test: the greedy return
    evals: list[dict] = field(default_factory=list)  # per test: evaluation timings
    skipped: list[dict] = field(default_factory=list)  # tests the run could not be evaluated on, and why
    reused: bool = False  # finished in an earlier invocation: loaded from ``<out>/runs/<name>/``
    retest: list[str] = field(default_factory=list)  # a reused run's test settings that changed: evaluated again
    selected: bool = True  # asked for by this invocation's --algos/--counts (else a saved run it includes)

    @property
    def label(self) -> str:
        return f"{NAMES[self.algo]} on {self.train} wolves"

    @property
    def name(self) -> str:
        """The run's directory under ``<out>/runs/``."""
        return f"{self.algo}_{self.train}"


def parse_algos(text: str | Sequence[str] | None, available: Sequence[str] | None = None,
                console: Console | None = None) -> list[str]:
    """The algorithms to run, in Table II's order. ``None``: every one that is registered.

    Unknown names raise ``ValueError``; ``udan`` asked for but not registered is reported and dropped.
    """
    available = list(algorithms() if available is None else available)
    if text is None:
        return [a for a in ALGOS if a in available]
    names = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if not names:
        raise ValueError("no algorithm given; choose from " + ", ".join(ALGOS))
    bad = [a for a in names if a not in ALGOS]
    if bad:
        raise ValueError(f"unknown algo(s) {', '.join(map(repr, bad))}; choose from {', '.join(ALGOS)}")
    missing = [a for a in names if a not in available]
    for a in missing:
        (console or Console(stderr=True)).print(
            f"[bold yellow]{a} is not available[/]: jaxmarl_lab.learners has no algorithm {a!r} registered yet "
            f"(registered: {', '.join(available)}); skipping it")
    chosen = [a for a in ALGOS if a in names and a in available]
    if not chosen:
        raise ValueError(f"none of the requested algorithms ({', '.join(names)}) is available")
    return chosen


def parse_counts(text: str | Sequence[int] | None, default: Sequence[int]) -> tuple[int, ...]:
    """Training wolf counts of the baselines: integers in ``1..20`` (the training worlds' ``n_max``)."""
    if text is None:
        return tuple(default)
    items = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for item in items:
        try:
            c = None if isinstance(item, bool | float) else int(str(item).strip())
        except ValueError:
            c = None
        if c is None or not 1 <= c <= N_MAX:
            raise ValueError(f"bad wolf count {item!r}: counts are integers in 1..{N_MAX} (the worlds' n_max)")
        out.append(c)
    if not out:
        raise ValueError("no wolf count given")
    return tuple(dict.fromkeys(out))


def parse_sets(items: Sequence[str] | None, algos: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``--set key=value`` (every algorithm whose config has ``key``) or ``--set algo:key=value``."""
    out: dict[str, dict[str, Any]] = {a: {} for a in algos}
    for item in items or []:
        target, sep, rest = item.partition(":")
        if sep and "=" not in target:
            if target not in ALGOS:
                raise ValueError(f"--set {item!r}: unknown algo {target!r}; choose from {', '.join(ALGOS)}")
            if target not in out:
                continue
            targets, kv = [target], rest
        else:
            targets, kv = list(algos), item
        ((key, value),) = parse_overrides([kv]).items()
        hit = [a for a in targets if key in _fields(a)]
        if not hit:
            raise ValueError(f"--set {item!r}: no learner option {key!r} for {', '.join(targets)}")
        for a in hit:
            out[a][key] = value
    return out


def parse_seeds(items: Sequence[str] | None, profile: Profile) -> dict[str, int]:
    """Seeds per run of every algorithm: the profile's, ``--seeds N`` (every algorithm) and
    ``--seeds algo:N`` (that one; wins over a plain ``N`` whatever their order)."""
    default, per = profile.seeds, dict(profile.algo_seeds)
    plain, named = None, {}
    for item in items or []:
        target, sep, value = str(item).rpartition(":")
        if sep and target not in ALGOS:
            raise ValueError(f"--seeds {item!r}: unknown algo {target!r}; choose from {', '.join(ALGOS)}")
        try:
            n = int(value)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"--seeds {item!r}: seeds must be an integer >= 1 (as N or ALGO:N)")
        if sep:
            named[target] = n
        else:
            plain = n
    if plain is not None:
        default, per = plain, {}
    return {a: named.get(a, per.get(a, default)) for a in ALGOS}


def common_seeds(runs: Sequence[Any]) -> int:
    """The most common seeds per run of the runs' algorithms (the smaller on a tie; 0 without runs)."""
    counts = list({r.algo: r.seeds for r in runs}.values()) or [0]
    return max(sorted(set(counts)), key=counts.count)


def seeds_text(runs: Sequence[Any]) -> str:
    """The runs' seeds per run: ``"2"``, or ``"2 (GCTDE-UDAN: 4)"`` for algorithms with another count."""
    per = {r.algo: r.seeds for r in runs}
    common = common_seeds(runs)
    other = [f"{NAMES[a]}: {n}" for a, n in per.items() if n != common]
    return f"{common}" + (f" ({', '.join(other)})" if other else "")


def _fields(algo: str) -> set[str]:
    return {f.name for f in dataclasses.fields(config_class(algo))}


def _world(profile: Profile, n_wolves: int | tuple[int, int], n_max: int) -> Any:
    return envs_jax.make("pursuit", **{**profile.world, "n_wolves": n_wolves, "n_max": n_max})


def _config(algo: str, profile: Profile, sets: dict[str, Any]) -> Any:
    known = _fields(algo)
    overrides = {k: v for k, v in profile.learner.get(algo, {}).items() if k in known}
    return learner_config("pursuit", algo, {**overrides, **sets})


_ABSTRACT: dict[int, tuple[Any, Any]] = {}


def abstract_params(trainer: Any) -> Any:
    """``jax.ShapeDtypeStruct`` of every parameter of ONE seed's ``trainer.init`` (traced, not run; memoised)."""
    hit = _ABSTRACT.get(id(trainer))
    if hit is None or hit[0] is not trainer:
        hit = _ABSTRACT[id(trainer)] = (trainer, jax.eval_shape(lambda k: trainer.init(k).params, jax.random.key(0)))
    return hit[1]


def _shapes(tree: Any, lead: int = 0) -> Any:
    """``(shape, dtype)`` per leaf, dropping ``lead`` leading axes."""
    return jax.tree.map(lambda x: (tuple(x.shape[lead:]), str(x.dtype)), tree)


def _same_shapes(a: Any, b: Any) -> bool:
    la, ta = jax.tree.flatten(a, is_leaf=lambda x: isinstance(x, tuple))
    lb, tb = jax.tree.flatten(b, is_leaf=lambda x: isinstance(x, tuple))
    return ta == tb and la == lb


def plan_runs(algos: Sequence[str], profile: Profile, counts: Sequence[int],
              sets: dict[str, dict[str, Any]], seeds: dict[str, int] | None = None) -> list[Run]:
    """Every run of the experiment with its config, trainer and seeds (default: the profile's); nothing is
    compiled yet."""
    runs = []
    for algo in algos:
        cfg = _config(algo, profile, sets.get(algo, {}))
        n = profile.seeds_of(algo) if seeds is None else seeds[algo]
        if algo == "udan":
            lo, hi = profile.udan_wolves
            tr20 = make_train(cfg, _world(profile, (lo, hi), N_MAX))
            tr30 = make_train(cfg, _world(profile, (lo, hi), N_MAX_GEN))
            free = _same_shapes(_shapes(abstract_params(tr20)), _shapes(abstract_params(tr30)))
            runs.append(Run(algo, f"{lo}-{hi}", (lo, hi), N_MAX if free else N_MAX_GEN, cfg,
                            tr20 if free else tr30, n))
        else:
            for c in counts:
                runs.append(Run(algo, str(c), c, N_MAX, cfg, make_train(cfg, _world(profile, c, N_MAX)), n))
    return runs


def _max_steps(profile: Profile) -> int:
    return int(profile.world.get("max_steps", 300))


def schedule(run: Run, profile: Profile) -> dict[str, float]:
    """Updates, env-steps per update, episodes and updates per episode of one run."""
    tr, cfg = run.trainer, run.config
    spu, updates = int(tr.steps_per_update), int(tr.num_updates)
    ep = _max_steps(profile)
    grad = int(getattr(cfg, "grad_steps", 1))
    return {"updates": updates, "env_steps_per_update": spu, "env_steps": updates * spu,
            "episodes": updates * spu / ep, "updates_per_episode": ep / spu, "grad_steps_per_episode": grad * ep / spu}


# ----------------------------------------------------------------------------------------------- jitted calls


def _mesh(n: int) -> Mesh:
    """A ``"seed"`` mesh over every device when ``n`` splits evenly over them, else over the first one."""
    devices = jax.devices()
    return seed_mesh(n, devices if n % len(devices) == 0 else devices[:1])


class Compiler:
    """Lowers jitted programs on the calling thread and compiles them on ``workers`` threads at once.

    XLA compiles outside the GIL, so on 2 cores two programs compile in about the time of one.
    ``fast=True`` compiles with XLA's backend optimisation level 0 (about half the compile time,
    several times slower code: for tiny runs).
    """

    def __init__(self, fast: bool = False, workers: int = 2) -> None:
        self.options = {"xla_backend_optimization_level": 0} if fast else None
        self.pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="xla-compile")
        self.compile_s = 0.0  # summed over programs (thread time)

    def submit(self, fn: Any, *args: Any) -> Future:
        """Lower ``fn`` on ``args`` (arrays or ``ShapeDtypeStruct``s) now; the future gives ``(compiled, seconds)``."""
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        t_lower = time.perf_counter() - t0

        def work() -> tuple[Any, float]:
            t1 = time.perf_counter()
            compiled = lowered.compile(compiler_options=self.options)
            seconds = t_lower + time.perf_counter() - t1
            self.compile_s += seconds
            return compiled, seconds

        return self.pool.submit(work)

    def close(self) -> None:
        """Stop the worker threads (programs not yet compiled are dropped)."""
        self.pool.shutdown(wait=True, cancel_futures=True)


def train_program(trainer: Any, seeds: int, base_seed: int = 0) -> tuple[Any, jax.Array]:
    """``(jitted fn, seed keys)``: every seed's whole run in ONE call, the seed axis split over the devices.

    Only the parameters and the metrics leave the call (not the replay buffers).
    """
    mesh = _mesh(seeds)

    def one(key: jax.Array) -> tuple[Any, dict]:
        state, metrics = trainer.train(key)
        return state.params, metrics

    return seed_jit(one, mesh), shard_seeds(seed_keys(seeds, base_seed), mesh)


def run_training(compiled: Any, keys: jax.Array, trainer: Any) -> tuple[Any, dict[str, np.ndarray], dict]:
    """Run a compiled :func:`train_program`: host ``(params [S, ...], {metric: [S, updates]}, timing)``.

    Raises ``FloatingPointError`` naming the first update with a non-finite metric.
    """
    t0 = time.perf_counter()
    params, metrics = jax.block_until_ready(compiled(keys))
    t_train = time.perf_counter() - t0
    params, metrics = jax.device_get((params, metrics))
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    check_metrics(metrics, 1)
    steps = int(keys.shape[0]) * int(trainer.num_updates) * int(trainer.steps_per_update)
    return params, metrics, {"train_s": t_train, "env_steps": steps, "env_steps_per_s": steps / max(t_train, 1e-9)}


def train_seeds(trainer: Any, seeds: int, fast_compile: bool = False,
                base_seed: int = 0) -> tuple[Any, dict[str, np.ndarray], dict[str, float]]:
    """Compile and run :func:`train_program` now: ``(params, metrics, {compile_s, train_s, env_steps, ...})``."""
    compiler = Compiler(fast_compile, workers=1)
    try:
        fn, keys = train_program(trainer, seeds, base_seed)
        compiled, t_compile = compiler.submit(fn, keys).result()
    finally:
        compiler.close()
    params, metrics, timing = run_training(compiled, keys, trainer)
    return params, metrics, {"compile_s": t_compile, **timing}


def eval_program(trainer: Any, env: Any, episodes: int, models: int) -> tuple[Any, tuple]:
    """``(jitted fn, abstract args)``: greedy mean per-agent return ``[M]`` of M stacked models on ``env``."""
    fn = seed_jit(lambda p, k: trainer.greedy_returns(p, k, episodes, env).mean(), _mesh(models))
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct((models, *x.shape), x.dtype), abstract_params(trainer))
    keys = jax.eval_shape(lambda: jax.vmap(jax.random.key)(jnp.zeros(models, jnp.int32)))
    return fn, (params, keys)


def run_eval(compiled: Any, params: Any, seed: int) -> tuple[np.ndarray, float]:
    """Run a compiled :func:`eval_program` on stacked host params; every model plays the SAME test episodes."""
    m = int(jax.tree.leaves(params)[0].shape[0])
    mesh = _mesh(m)
    args = (shard_seeds(params, mesh), shard_seeds(jax.vmap(jax.random.key)(jnp.full(m, seed)), mesh))
    t0 = time.perf_counter()
    out = np.asarray(jax.block_until_ready(compiled(*args)))
    return out, time.perf_counter() - t0


def evaluate(trainer: Any, params: Any, env: Any, episodes: int, seed: int,
             fast_compile: bool = False) -> tuple[np.ndarray, dict[str, float]]:
    """Compile and run :func:`eval_program` now: ``(returns [M], {compile_s, eval_s})``."""
    m = int(jax.tree.leaves(params)[0].shape[0])
    compiler = Compiler(fast_compile, workers=1)
    try:
        compiled, t_compile = compiler.submit(*_flat(eval_program(trainer, env, episodes, m))).result()
    finally:
        compiler.close()
    out, t_eval = run_eval(compiled, params, seed)
    return out, {"compile_s": t_compile, "eval_s": t_eval}


def _flat(program: tuple[Any, tuple]) -> tuple:
    fn, args = program
    return (fn, *args)


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *x: np.concatenate(x, 0), *trees)


def _index(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


# ----------------------------------------------------------------------------------------------- GIF


def greedy_step(trainer: Any) -> Any:
    """``f(params, ts, key, carry, first) -> (actions [n], carry)``: the trainer's greedy action on one world.

    Value learners (recurrent ones with their carry) act with epsilon 0, policy learners with ``greedy=True``.
    """
    recurrent = bool(getattr(trainer, "recurrent", False))
    takes_greedy = "greedy" in inspect.signature(trainer.act).parameters

    def f(params: Any, ts: Any, key: jax.Array, carry: Any, first: jax.Array) -> tuple[jax.Array, Any]:
        batch = jax.tree.map(lambda x: x[None], ts)
        if recurrent:
            a, carry = trainer.act(params, batch, key, 0.0, carry, first[None])
        elif takes_greedy:
            a = trainer.act(params, batch, key, greedy=True)
        else:
            a = trainer.act(params, batch, key, 0.0)
        return a[0], carry

    return f


def _initial_carry(trainer: Any) -> Any:
    if not getattr(trainer, "recurrent", False):
        return None
    make = getattr(trainer, "initial_carry", None) or trainer.net.initial_carry
    return make((1, trainer.n))


def play(trainer: Any, params: Any, env: Any, key: jax.Array, steps: int, fast_compile: bool = False) -> list[Any]:
    """World states of one greedy episode of ``params`` on ``env`` (reset state first), at most ``steps`` steps."""
    act = greedy_step(trainer)

    def step(key, state, ts, carry, first):
        k_act, k_env = jax.random.split(key)
        action, carry = act(params, ts, k_act, carry, first)
        state, ts = env.step(k_env, state, action)
        return state, ts, carry

    k_reset, key = jax.random.split(key)
    state, ts = jax.jit(env.reset)(k_reset)
    carry, states = _initial_carry(trainer), [state]
    keys = jax.random.split(key, steps)
    options = {"xla_backend_optimization_level": 0} if fast_compile else None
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


# ----------------------------------------------------------------------------------------------- outputs


def _fmt(values: Sequence[float] | None) -> str:
    if values is None or len(values) == 0:
        return "—"
    v = np.asarray(values, np.float64)
    return f"{round(float(v.mean()), 2) + 0.0:.2f} ± {v.std():.2f}"  # + 0.0: no "-0.00"


def summary(results: list[dict]) -> dict[tuple[str, str, str], list[float]]:
    """``{(algo, train, test): [return of every seed]}``."""
    out: dict[tuple[str, str, str], list[float]] = {}
    for r in results:
        out.setdefault((r["algo"], r["train"], r["test"]), []).append(r["return"])
    return out


def _rows(results: list[dict], cells) -> list[list[str]]:
    """Table II's rows: per algorithm, ``cells(ours, paper)`` for every training column (8-20 test)."""
    s = summary(results)
    rows = []
    for algo in ALGOS:
        row = [NAMES[algo]]
        for col in TRAIN_COLUMNS:
            paper = PAPER[algo].get(col)
            row += cells(s.get((algo, col, "8-20")), paper)
        rows.append(row)
    return rows


def table_rows(results: list[dict]) -> list[list[str]]:
    """Table II's rows for markdown: ours (mean ± std over seeds) and the paper's, two cells per column."""
    return _rows(results, lambda ours, paper: ["", ""] if paper is None else [_fmt(ours), f"{paper:g}"])


def console_rows(results: list[dict]) -> list[list[str]]:
    """Table II for the terminal: one cell per training column, ours over the paper's number."""
    return _rows(results, lambda ours, paper: [""] if paper is None else [f"{_fmt(ours)}\n[dim]paper {paper:g}[/]"])


def generalisation_rows(runs: list[Run], results: list[dict], tests: Sequence[str] = tuple(TESTS)) -> list[list[str]]:
    """Per run: ours on every test setting (n/a where the parameters cannot take that many slots)."""
    s = summary(results)
    return [[NAMES[r.algo], r.train] + [_fmt(s[(r.algo, r.train, t)]) if (r.algo, r.train, t) in s else "n/a"
                                        for t in tests] for r in runs if r.status == "done"]


def gen_head(tests: Sequence[str] = tuple(TESTS)) -> list[str]:
    """Header of the generalisation table."""
    return ["algorithm", "trained on"] + [f"test {t}" for t in tests]


TABLE_HEAD = ["algorithm"] + [f"{c}: {w}" for c in TRAIN_COLUMNS for w in ("ours", "paper")]


def _markdown(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def write_table(path: Path, runs: list[Run], results: list[dict], profile: Profile, episodes: int) -> str:
    """``table.md``: Table II with the paper's numbers, the generalisation table and what the codes are worth."""
    silent = silent_rows(results)
    text = "\n".join([
        "# Table II: average per-wolf episode reward, Cooperative Pursuit (test: 8-20 wolves)", "",
        f"Columns: the training wolf count (baselines) or range (GCTDE-UDAN). Ours: mean ± std over "
        f"{seeds_text([r for r in runs if r.status == 'done'])} seed(s) of the greedy policy's mean per-wolf "
        f"episode return on {episodes} test episodes with 8-20 wolves "
        f"(profile `{profile.name}`); paper: Table II of the GCTDE-UDAN paper. — : not run.", "",
        _markdown(TABLE_HEAD, table_rows(results)), "",
        "## Generalisation (same models; more than 20 wolves on worlds with 30 wolf slots)", "",
        "n/a: the model's parameter shapes depend on the number of wolf slots (agent-id one-hot, mixer or critic "
        "sized by n_max = 20), so it cannot act for 25 or 30 wolves.", "",
        _markdown(gen_head(profile.tests), generalisation_rows(runs, results, profile.tests)), "",
    ] + ([] if not silent else [
        "## Communication at test time (same models and 8-20 test episodes, every code 0)", "",
        "Gain of the codes: per seed, the return with communication minus the return with every code 0.", "",
        _markdown(SILENT_HEAD, silent), "",
    ]))
    path.write_text(text)
    return text


def write_results_csv(path: Path, results: list[dict]) -> None:
    """``results.csv``: one row per algorithm, training setting, seed and test setting."""
    cols = ["algo", "train", "seed", "test", "return", "n_max", "episodes"]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in results:
            w.writerow({k: r[k] for k in cols})


CURVES_HEAD = "algo,train,seed,update,episodes,return\n"


def _curve(r: Run, profile: Profile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(training return [S, U], episodes [U] at the end of each update, [S, U] whether an episode has ended)``."""
    ret = np.asarray(r.metrics["return"], np.float64)  # [S, U]
    episodes = np.arange(1, ret.shape[1] + 1) * r.trainer.steps_per_update / _max_steps(profile)
    ended = np.cumsum(np.asarray(r.metrics["episodes"]), axis=1) > 0  # the metric means something
    return ret, episodes, ended


def curve_rows(r: Run, profile: Profile) -> str:
    """``curves.csv``'s rows of one run (no header): every seed's training return per update, once one has ended."""
    ret, episodes, ended = _curve(r, profile)
    return "".join(f"{r.algo},{r.train},{s},{u + 1},{episodes[u]:.4f},{ret[s, u]:.6g}\n"
                   for s in range(ret.shape[0]) for u in np.flatnonzero(ended[s]))


def write_curves(out: Path, runs: list[Run], profile: Profile) -> None:
    """``curves.png`` (Fig. 5(a)-style learning curves) and ``curves.csv`` (the numbers behind them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"dqn": "tab:blue", "vdn": "tab:orange", "qmix": "tab:green", "coma": "tab:purple", "udan": "tab:red"}
    styles = {"10": ":", "15": "--", "20": "-"}
    fig, ax = plt.subplots(figsize=(9, 5.5))
    buf = io.StringIO()
    buf.write(CURVES_HEAD)
    done = [r for r in runs if r.status == "done"]
    for r in done:
        ret, episodes, ended = _curve(r, profile)
        buf.write(curve_rows(r, profile))
        first = int(np.argmax(ended.all(0))) if ended.all(0).any() else ret.shape[1]
        ret, episodes = ret[:, first:], episodes[first:]
        if ret.shape[1] == 0:
            continue
        w = max(1, ret.shape[1] // 50)
        kernel = np.ones(w) / w
        smooth = np.stack([np.convolve(x, kernel, mode="valid") for x in ret])
        x = episodes[w - 1:]
        mean, std = smooth.mean(0), smooth.std(0)
        kw = dict(color=colours[r.algo], linestyle=styles.get(r.train, "-"), linewidth=2.2 if r.algo == "udan" else 1.4)
        ax.plot(x, mean, label=f"{NAMES[r.algo]} ({r.train})", **kw)
        ax.fill_between(x, mean - std, mean + std, color=colours[r.algo], alpha=0.15, linewidth=0)
    ax.set_xlabel(f"episodes ({_max_steps(profile)} env-steps each)")
    ax.set_ylabel("average per-wolf episode reward (training, exploring)")
    ax.set_title(f"Cooperative Pursuit, profile {profile.name}: mean ± std over {seeds_text(done)} seeds "
                 "(moving average over 2% of a run)")
    ax.grid(alpha=0.3)
    if done:
        ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
    (out / "curves.csv").write_text(buf.getvalue())


def versions() -> dict[str, str]:
    """Versions of Python, the main packages and the git commit of the working tree."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for p in ("jax", "jaxlib", "flax", "optax", "flashbax", "numpy", "rich", "matplotlib"):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "missing"
    try:
        root = Path(__file__).resolve().parents[1]
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                           timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = "unknown"
    return out


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple | set):
        return list(x)
    return str(x)


def _to_dict(cfg: Any) -> dict:
    return cfg.to_dict() if hasattr(cfg, "to_dict") else dataclasses.asdict(cfg)


# ----------------------------------------------------------------------------------------------- estimate


def estimate(runs: list[Run], profile: Profile, episodes: int, console: Console) -> dict:
    """Time a short run of each algorithm and its evaluations, and extrapolate linearly to the profile.

    Per algorithm: its training program and its evaluation programs are compiled (on 2 threads,
    as :func:`main` does), ``ESTIMATE_UPDATES`` updates of every seed are timed and the evaluations
    are run on as many models as the profile evaluates. Estimate = compile phase (every program's
    measured compile time over the parallelism measured here) + per-update time x updates of every
    run + evaluation time + the GIF.
    """
    by_algo: dict[str, list[Run]] = {}
    for r in runs:
        by_algo.setdefault(r.algo, []).append(r)
    compiler = Compiler(profile.fast_compile)
    jobs: dict[str, dict] = {}
    t0 = time.perf_counter()
    with console.status("compiling one short run and the evaluations of every algorithm ..."):
        for algo, group in by_algo.items():
            r = group[-1]
            k = min(int(r.trainer.num_updates), ESTIMATE_UPDATES)
            cfg = dataclasses.replace(r.config, total_steps=k * int(r.trainer.steps_per_update))
            short = make_train(cfg, _world(profile, r.n_wolves, r.n_max))
            fn, keys = train_program(short, r.seeds)
            job = {"k": k, "trainer": short, "keys": keys, "train": compiler.submit(fn, keys), "evals": []}
            for test, env, trainer in _eval_targets(r, profile):
                if _same_shapes(_shapes(abstract_params(trainer)), _shapes(abstract_params(r.trainer))):
                    m = len(group) * r.seeds
                    job["evals"].append((test, compiler.submit(*_flat(eval_program(trainer, env, episodes, m)))))
            jobs[algo] = job
        for job in jobs.values():
            job["train"] = job["train"].result()
            job["evals"] = [(test, f.result()) for test, f in job["evals"]]
    wall_compile = time.perf_counter() - t0
    parallel = max(1.0, compiler.compile_s / max(wall_compile, 1e-9))
    compiler.close()
    rows, compile_total, run_total = [], 0.0, 0.0
    for algo, job in jobs.items():
        group = by_algo[algo]
        (compiled, t_train_compile) = job["train"]
        with console.status(f"timing {job['k']} updates of {NAMES[algo]} ..."):
            params, _, t = run_training(compiled, job["keys"], job["trainer"])
        per_update = t["train_s"] / job["k"]
        full = int(group[-1].trainer.num_updates)
        models = _stack([params] * len(group))
        t_eval, t_eval_compile = 0.0, 0.0
        for _, (c, seconds) in job["evals"]:
            with console.status(f"timing the evaluations of {NAMES[algo]} ..."):
                t_eval += run_eval(c, models, 0)[1]
            t_eval_compile += seconds
        compile_total += t_train_compile * len(group) + t_eval_compile
        train = per_update * full * len(group)
        run_total += train + t_eval
        rows.append({"algo": algo, "runs": len(group), "updates": full, "compile_s": t_train_compile,
                     "s_per_update": per_update, "train_s": train, "eval_compile_s": t_eval_compile,
                     "eval_s": t_eval})
    gif = 5.0 + profile.gif_steps * 0.05  # one compile and the frames
    total = compile_total / parallel + run_total + gif
    t = Table(title=f"estimate of the {profile.name} profile ({seeds_text(runs)} seeds; "
                    f"{ESTIMATE_UPDATES} updates timed)")
    for c in ("algorithm", "runs", "updates/run", "compile s", "s/update", "training", "eval compile s", "eval"):
        t.add_column(c, justify="right")
    for row in rows:
        t.add_row(NAMES[row["algo"]], str(row["runs"]), str(row["updates"]), f"{row['compile_s']:.1f}",
                  f"{row['s_per_update']:.3f}", _hms(row["train_s"]), f"{row['eval_compile_s']:.1f}",
                  _hms(row["eval_s"]))
    console.print(t)
    colour = "green" if total <= profile.budget_s else "red"
    load = os.getloadavg()
    console.print(f"compile phase {_hms(compile_total / parallel)} ({compile_total:.0f} s of compiling at the "
                  f"measured parallelism {parallel:.2f}), training + evaluation {_hms(run_total)}, GIF ~{gif:.0f} s")
    console.print(f"[bold {colour}]estimated total {_hms(total)}[/] (budget {_hms(profile.budget_s)}; load average "
                  f"{load[0]:.1f} on {os.cpu_count()} cores)")
    return {"algorithms": rows, "compile_s": compile_total, "compile_parallelism": parallel,
            "train_eval_s": run_total, "gif_s": gif, "total_s": total, "budget_s": profile.budget_s,
            "load_average": load}


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _eval_targets(run: Run, profile: Profile) -> list[tuple[str, Any, Any]]:
    """``(test, test world, trainer acting on it)`` per test setting; the trainer shares the run's config."""
    out, trainers = [], {run.n_max: run.trainer}
    for test in profile.tests:
        wolves = TESTS[test]
        n_max = run.n_max if test == "8-20" else N_MAX_GEN
        env = _world(profile, wolves, n_max)
        if n_max not in trainers:
            trainers[n_max] = make_train(run.config, env)
        out.append((test, env, trainers[n_max]))
    return out


def _eval_jobs(runs: list[Run], profile: Profile, episodes: int,
               compiler: Compiler) -> dict[tuple[str, int, str], dict]:
    """Submit one evaluation program of a run's seeds per (algorithm, train n_max, test) of the runs to train.

    Every run of that algorithm and ``n_max`` is evaluated with it on its own, right after its
    training (so that a finished run can be saved). Tests whose world needs other parameter shapes
    than the runs have go to the runs' ``skipped``.
    """
    jobs: dict[tuple[str, int, str], dict] = {}
    groups: dict[tuple[str, int], list[Run]] = {}
    for r in runs:
        if r.status == "planned":
            groups.setdefault((r.algo, r.n_max), []).append(r)
    for (algo, n_max), members in sorted(groups.items(), key=lambda g: _COST_ORDER.index(g[0][0])):
        shapes = _shapes(abstract_params(members[0].trainer))
        for test, env, trainer in _eval_targets(members[0], profile):
            if not _same_shapes(_shapes(abstract_params(trainer)), shapes):
                for r in members:
                    r.skipped.append(_shape_skip(r, test, env))
                continue
            try:
                future = compiler.submit(*_flat(eval_program(trainer, env, episodes, members[0].seeds)))
            except Exception as err:
                for r in members:
                    r.skipped.append({"algo": algo, "train": r.train, "test": test,
                                      "why": f"evaluation failed to trace: {type(err).__name__}: {err}"})
                continue
            jobs[(algo, n_max, test)] = {"algo": algo, "test": test, "env": env, "trainer": trainer,
                                         "members": members, "future": future}
    return jobs


def _shape_skip(r: Run, test: str, env: Any) -> dict:
    return {"algo": r.algo, "train": r.train, "test": test,
            "why": f"parameter shapes depend on n_max ({r.n_max} -> {env.n_max})"}


def episode_seed(test: str) -> int:
    """The seed that draws a test setting's episodes (the same for every model)."""
    return 10_000 + list(TESTS).index(test)


def seed_rows(algo: str, train: str, test: str, returns: Any, n_max: int, episodes: int) -> list[dict]:
    """``results.csv`` rows of one model's seeds on one test: ``returns [seeds]``."""
    return [{"algo": algo, "train": train, "seed": sd, "test": test, "return": float(ret), "n_max": n_max,
             "episodes": episodes} for sd, ret in enumerate(np.asarray(returns))]


def evaluate_run(r: Run, jobs: dict[tuple[str, int, str], dict], profile: Profile, episodes: int,
                 console: Console, prefix: str = "") -> None:
    """Every seed of a trained run on each test setting with the compiled programs of :func:`_eval_jobs`.

    Fills ``r.results`` (per seed and test), ``r.evals`` (per test: its share of the program's compile
    time and its evaluation time) and ``r.skipped``; every model plays the same test episodes.
    """
    for test in profile.tests:
        job = jobs.get((r.algo, r.n_max, test))
        if job is None:  # skipped when the programs were traced
            continue
        if job.get("compiled") is None:
            r.skipped.append({"algo": r.algo, "train": r.train, "test": test,
                              "why": f"evaluation failed to compile: {job.get('error')}"})
            continue
        with console.status(f"{prefix}evaluating {r.label} on {test} wolves ..."):
            ret, t_eval = run_eval(job["compiled"], r.params, episode_seed(test))
        r.evals.append({"algo": r.algo, "train": r.train, "test": test, "n_max": job["env"].n_max,
                        "models": len(ret), "compile_s": job["compile_s"] / job.get("users", 1), "eval_s": t_eval})
        r.results.extend(seed_rows(r.algo, r.train, test, ret, job["env"].n_max, episodes))


def retest_run(r: Run, profile: Profile, episodes: int, store: Path, console: Console) -> None:
    """Evaluate a saved run again on this invocation's tests and test episodes; its training is kept.

    The same programs and episodes as a run trained now would be tested with (so the results are
    those of a fresh run). Its timings keep the training and its compile, and take the new
    evaluation's compile and run times.
    """
    t = r.timing
    train_compile = t.get("compile_wall_s", 0.0) * t.get("compile_s", 0.0) / max(
        t.get("compile_s", 0.0) + t.get("eval_compile_s", 0.0), 1e-9)
    params = r.params if r.params is not None else load_params(r, store / r.name)
    r.params, r.results, r.evals, r.skipped = params, [], [], []
    shapes = _shapes(abstract_params(r.trainer))
    for test, env, trainer in _eval_targets(r, profile):
        if not _same_shapes(_shapes(abstract_params(trainer)), shapes):
            r.skipped.append(_shape_skip(r, test, env))
            continue
        with console.status(f"evaluating {r.label} again on {test} wolves ({episodes} episodes) ..."):
            ret, tm = evaluate(trainer, params, env, episodes, episode_seed(test), profile.fast_compile)
        r.evals.append({"algo": r.algo, "train": r.train, "test": test, "n_max": env.n_max, "models": len(ret), **tm})
        r.results.extend(seed_rows(r.algo, r.train, test, ret, env.n_max, episodes))
    add_silent(r, profile, episodes, store, console)
    t["eval_compile_s"] = sum(e["compile_s"] for e in r.evals)
    t["compile_wall_s"] = train_compile + t["eval_compile_s"]
    t["eval_s"] = sum(e["eval_s"] for e in r.evals)
    t["wall_s"] = t["compile_wall_s"] + t.get("train_s", 0.0) + t["eval_s"]


SILENT = "8-20 silent"  # test name of the rows of :func:`add_silent` (every code 0)


def silenced(config: Any) -> Any | None:
    """``config`` with communication off (every code 0, same parameters), or None if it does not communicate."""
    if getattr(config, "communicate", None) is True:
        return dataclasses.replace(config, communicate=False)
    return None


def add_silent(r: Run, profile: Profile, episodes: int, store: Path, console: Console) -> None:
    """Add to a finished communicating run's results its seeds on the 8-20 test episodes with every code 0.

    The same models and episodes as the "8-20" test, so the difference is what the codes are worth
    at test time (test name :data:`SILENT`). Nothing to do for other learners, profiles without
    ``silent_test`` or runs that have these rows already (saved ones).
    """
    cfg = silenced(r.config)
    if not profile.silent_test or r.status != "done" or cfg is None or any(x["test"] == SILENT for x in r.results):
        return
    env = _world(profile, TESTS["8-20"], r.n_max)
    with console.status(f"evaluating {r.label} on 8-20 wolves with every code 0 ..."):
        params = r.params if r.params is not None else load_params(r, store / r.name)
        ret, _ = evaluate(make_train(cfg, env), params, env, episodes, episode_seed("8-20"), profile.fast_compile)
    r.results.extend(seed_rows(r.algo, r.train, SILENT, ret, env.n_max, episodes))


def silent_rows(results: list[dict]) -> list[list[str]]:
    """Per communicating run: the 8-20 test with its codes and with every code 0, and the difference."""
    s = summary(results)
    rows = []
    for (algo, train, test), silent in s.items():
        if test != SILENT:
            continue
        talking = s[(algo, train, "8-20")]
        diff = np.asarray(talking) - np.asarray(silent)
        rows.append([NAMES[algo], train, _fmt(talking), _fmt(silent), _fmt(diff)])
    return rows


SILENT_HEAD = ["algorithm", "trained on", "test 8-20", "test 8-20, codes 0", "gain of the codes"]


# ----------------------------------------------------------------------------------------------- resuming

RUNS_DIR = "runs"  # <out>/runs/<algo>_<setting>/: one finished (trained and evaluated) run each
RUN_FILES = ("run.json", "results.csv", "curves.csv", "metrics.npz", "params.npz")


def _plain(x: Any) -> Any:
    """``x`` as it reads back from JSON (tuples are lists)."""
    return json.loads(json.dumps(x, default=_json_default))


def run_config(r: Run, profile: Profile, episodes: int) -> dict:
    """What a finished run was trained and evaluated with; a saved run is reused only if this is equal."""
    return _plain({"profile": profile.name, "world": profile.world, "algo": r.algo, "train": r.train,
                   "n_wolves": r.n_wolves, "n_max": r.n_max, "learner": _to_dict(r.config), "seeds": r.seeds,
                   "base_seed": 0, "eval_episodes": episodes, "tests": list(profile.tests)})


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


RETEST_KEYS = ("eval_episodes", "tests")  # run_config keys a saved run can change by evaluating it again


_UNSET = object()


def diff_keys(saved: dict, now: dict) -> list[str]:
    """Every dotted key (``learner.lr``) whose value differs, sorted."""
    a, b = _flatten(saved), _flatten(now)
    return [k for k in sorted(set(a) | set(b)) if a.get(k, _UNSET) != b.get(k, _UNSET)]


def config_diff(saved: dict, now: dict) -> list[str]:
    """``"key (saved X, now Y)"`` for every dotted key (``learner.lr``) whose value differs."""
    a, b = _flatten(saved), _flatten(now)

    def show(v: Any) -> str:
        return "unset" if v is _UNSET else json.dumps(v)

    return [f"{k} (saved {show(a.get(k, _UNSET))}, now {show(b.get(k, _UNSET))})" for k in diff_keys(saved, now)]


def how_to_reuse(saved: dict, now: dict) -> str:
    """What a saved run of config ``saved`` needs to be this command's run of config ``now``: ``"reuse"``
    (equal), ``"retest"`` (only :data:`RETEST_KEYS` differ), ``"extend"`` (fewer seeds, maybe other test
    settings: the missing seeds are trained, every seed is evaluated) or ``"retrain"`` (anything else)."""
    top = {k.split(".", 1)[0] for k in diff_keys(saved, now)}
    if not top:
        return "reuse"
    if top <= set(RETEST_KEYS):
        return "retest"
    fewer = isinstance(saved.get("seeds"), int) and saved["seeds"] < now["seeds"]
    return "extend" if fewer and top <= {"seeds", *RETEST_KEYS} else "retrain"


def load_saved(store: Path, console: Console) -> dict[str, dict]:
    """``{name: run.json}`` of every finished run under ``store``; leftovers of a killed save are removed."""
    saved: dict[str, dict] = {}
    if not store.is_dir():
        return saved
    for d in sorted(store.iterdir()):
        if d.name.startswith("."):
            if d.is_dir() and ".tmp-" in d.name:
                shutil.rmtree(d, ignore_errors=True)
            continue
        if not d.is_dir():
            continue
        try:
            meta = json.loads((d / "run.json").read_text())
            missing = [f for f in RUN_FILES if not (d / f).is_file()]
            if missing or meta.get("name") != d.name:
                raise ValueError(f"missing {', '.join(missing)}" if missing else "a run.json of another run")
        except (OSError, ValueError) as err:
            console.print(f"[yellow]{d} is not a finished run ({type(err).__name__}: {err}); it is trained again "
                          f"if this invocation plans it[/]")
            continue
        saved[d.name] = meta
    return saved


def save_run(r: Run, store: Path, profile: Profile, episodes: int, stamp: dict | None = None) -> Path:
    """Write a trained and evaluated run to ``store/<name>/`` atomically (a temporary directory, then a rename).

    ``run.json`` (its config as :func:`run_config`, schedule, timings, results, evaluations, skipped tests),
    ``results.csv`` and ``curves.csv`` (its rows of the experiment's files), ``metrics.npz`` (every
    training metric ``[seeds, updates]``) and ``params.npz`` (every seed's parameters, the leaves of
    the parameter pytree in order, leading axis seeds).
    """
    store.mkdir(parents=True, exist_ok=True)
    final, tmp = store / r.name, store / f".{r.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    leaves = jax.tree.leaves(r.params)
    with (tmp / "params.npz").open("wb") as f:
        np.savez(f, **{f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
    with (tmp / "metrics.npz").open("wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in r.metrics.items()})
    write_results_csv(tmp / "results.csv", r.results)
    (tmp / "curves.csv").write_text(CURVES_HEAD + curve_rows(r, profile))
    meta = {"name": r.name, "algo": r.algo, "train": r.train, "n_wolves": r.n_wolves, "n_max": r.n_max,
            "status": r.status, "config": run_config(r, profile, episodes), "schedule": schedule(r, profile),
            "timing": r.timing, "results": r.results, "evaluations": r.evals, "skipped": r.skipped,
            "params": {"leaves": len(leaves), "tree": str(jax.tree.structure(r.params))},
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **(stamp or {})}
    (tmp / "run.json").write_text(json.dumps(meta, indent=2, default=_json_default))
    if final.exists():  # an unfinished or broken copy (load_saved did not take it)
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def load_run(r: Run, meta: dict, directory: Path) -> None:
    """Fill ``r`` from a saved run (its parameters stay on disk: :func:`load_params`)."""
    r.status, r.reused = "done", True
    r.timing = dict(meta["timing"])
    r.results, r.evals, r.skipped = list(meta["results"]), list(meta["evaluations"]), list(meta["skipped"])
    with np.load(directory / "metrics.npz") as z:
        r.metrics = {k: z[k] for k in z.files}


def extend_run(r: Run, params: Any, metrics: dict[str, np.ndarray], timing: dict, store: Path) -> None:
    """Put the seeds just trained (``base_seed`` on) after the saved run's: parameters, metrics and times."""
    saved = load_params(r, store / r.name)
    r.params = jax.tree.map(lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)]), saved, params)
    r.metrics = {k: np.concatenate([r.metrics[k], v]) for k, v in metrics.items()}
    t = r.timing
    t["extended"] = {"from_seeds": r.base_seed, "to_seeds": r.seeds, "saved_train_s": t.get("train_s", 0.0),
                     "new_train_s": timing["train_s"]}
    t["train_s"] = t.get("train_s", 0.0) + timing["train_s"]
    t["env_steps"] = t.get("env_steps", 0) + timing["env_steps"]
    t["env_steps_per_s"] = timing["env_steps_per_s"]  # of the seeds trained now


def _seed_range(r: Run) -> str:
    new = r.seeds - r.base_seed
    if not r.base_seed:
        return f"{new} seeds"
    return f"{new} more seed(s), {r.base_seed}-{r.seeds - 1} ({r.base_seed} saved)"


def load_params(r: Run, directory: Path) -> Any:
    """Every seed's saved parameters (leading axis seeds), in the structure of ``r.trainer``'s parameters."""
    abstract = abstract_params(r.trainer)
    want, treedef = jax.tree.flatten(abstract)
    with np.load(directory / "params.npz") as z:
        if len(z.files) != len(want):
            raise ValueError(f"{directory}: {len(z.files)} saved parameter arrays, the trainer has {len(want)}")
        leaves = [z[f"leaf_{i:04d}"] for i in range(len(want))]
    for i, (x, a) in enumerate(zip(leaves, want, strict=True)):
        if tuple(x.shape[1:]) != tuple(a.shape):
            raise ValueError(f"{directory}: saved parameter {i} has shape {x.shape[1:]}, the trainer's {a.shape}")
        if x.dtype != a.dtype:
            leaves[i] = x.view(a.dtype) if x.dtype.itemsize == np.dtype(a.dtype).itemsize else x.astype(a.dtype)
    return jax.tree.unflatten(treedef, leaves)


def resume(runs: list[Run], profile: Profile, episodes: int, set_items: Sequence[str] | None,
           out: Path, fresh: bool, console: Console, seeds: dict[str, int] | None = None) -> list[Run]:
    """Every run of the outputs: this invocation's ``runs`` and the finished runs saved under ``<out>/runs``.

    A saved run of this invocation whose :func:`run_config` is equal is loaded and marked reused
    (it is not trained again). A saved run outside ``--algos``/``--counts`` is compared with the
    config this command would give it (``--set`` as if its algorithm were asked for) and, when
    equal, joins the tables. A saved run that differs only in its test settings (:data:`RETEST_KEYS`:
    ``--episodes``, the profile's tests) is reused too, with ``retest`` naming the differences: the
    caller evaluates it again (:func:`retest_run`). A saved run of fewer seeds (``--seeds``; its
    test settings may differ too) is extended: its training is loaded, the caller trains the
    missing seeds only (``base_seed``) and evaluates every seed. Any other difference raises ``ValueError``
    naming the run and the differing keys; ``fresh`` discards every saved run instead.
    """
    store = out / RUNS_DIR
    if fresh:
        if store.is_dir():
            shutil.rmtree(store)
        return runs
    saved = load_saved(store, console)
    if not saved:
        return runs
    available = [a for a in ALGOS if a in algorithms()]
    sets_all = parse_sets(set_items, available)
    by_name = {r.name: r for r in runs}
    errors, pairs, extra = [], [], []
    for name, meta in saved.items():
        r = by_name.get(name)
        if r is None:
            algo, train = meta.get("algo"), str(meta.get("train"))
            if algo not in available:
                console.print(f"[yellow]{store / name}: algorithm {algo!r} is not available; left out[/]")
                continue
            if algo == "udan":
                (r,) = plan_runs([algo], profile, (), sets_all, seeds)
            elif train.isdigit() and 1 <= int(train) <= N_MAX:
                (r,) = plan_runs([algo], profile, [int(train)], sets_all, seeds)
            else:
                r = None
            if r is None or r.name != name:
                errors.append(f"{store / name}: not a run of profile {profile.name} "
                              f"({NAMES[algo]} trains on {r.train if r else f'1-{N_MAX}'} wolves)")
                continue
            r.selected = False
            extra.append(r)
        saved_cfg, now = meta.get("config", {}), run_config(r, profile, episodes)
        how = how_to_reuse(saved_cfg, now)
        if how == "retrain" or (how == "extend" and not r.selected):  # add seeds only to the runs asked for
            errors.append(f"{store / name}: {'; '.join(config_diff(saved_cfg, now))}")
        else:
            r.retest = config_diff(saved_cfg, now) if how == "retest" else []
            pairs.append((r, meta, store / name, how))
    if errors:
        raise ValueError("finished runs in " + str(store) + " were made with other settings than this command's:\n  "
                         + "\n  ".join(errors) + "\npass --fresh to discard the saved runs (or choose another --out)")
    for r, meta, directory, how in pairs:
        load_run(r, meta, directory)
        if how == "extend":  # train the missing seeds now, then evaluate every seed as a fresh run would be
            r.status, r.reused, r.base_seed = "planned", False, int(meta["config"]["seeds"])
            r.results, r.evals, r.skipped = [], [], []
    # Table II's order; this invocation's runs keep theirs, saved ones outside it follow their algorithm's
    return sorted([*runs, *extra], key=lambda r: (ALGOS.index(r.algo), not r.selected,
                                                  0 if r.selected else int(r.train.split("-")[0])))


# ----------------------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m experiments.udan_pursuit", description=__doc__.splitlines()[0])
    p.add_argument("--profile", choices=sorted(PROFILES), default="full")
    p.add_argument("--algos", help=f"comma-separated subset of {','.join(ALGOS)} (default: every registered one)")
    p.add_argument("--counts", help="baselines' training wolf counts (default: the profile's, full: 10,15,20)")
    p.add_argument("--seeds", action="append", metavar="[ALGO:]N",
                   help="seeds per run, of every algorithm or of ALGO (repeatable; default: the profile's). A saved "
                        "run of fewer seeds trains only the missing ones")
    p.add_argument("--episodes", type=int, help="test episodes per model and test setting")
    p.add_argument("--set", action="append", metavar="[ALGO:]KEY=VALUE", help="learner option (repeatable)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--no-gif", action="store_true")
    p.add_argument("--estimate", action="store_true", help="time short runs, print the profile's estimate, exit")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help=f"JAX's persistent compilation cache (the command line's default: {DEFAULT_CACHE})")
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    p.add_argument("--fresh", action="store_true",
                   help=f"discard the finished runs saved in OUT/{RUNS_DIR}/ (default: reuse those made with the "
                        "same settings, train the rest)")
    return p


def enable_cache(directory: Path) -> None:
    """Keep compiled XLA programs in ``directory``: a rerun with the same settings skips its compile phase."""
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def main(argv: list[str] | None = None, console: Console | None = None) -> dict:
    """Run the experiment; returns a summary (the output paths, rows of the tables, wall time).

    Every run is saved under ``<out>/runs/`` once trained and evaluated; the same command again
    reuses the saved runs (see :func:`resume`) and trains only the missing ones.
    """
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    con = console or Console()
    args = build_parser().parse_args(argv)
    profile = PROFILES[args.profile]
    seeds = parse_seeds(args.seeds, profile)
    episodes = profile.eval_episodes if args.episodes is None else args.episodes
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    algos = parse_algos(args.algos, console=con)
    counts = parse_counts(args.counts, profile.counts)
    sets = parse_sets(args.set, algos)
    runs = plan_runs(algos, profile, counts, sets, seeds)
    out = Path(args.out)
    store = out / RUNS_DIR
    if not args.estimate:
        runs = resume(runs, profile, episodes, args.set, out, args.fresh, con, seeds)
    if args.cache is not None and not args.no_cache:
        enable_cache(args.cache)

    devices = jax.devices()
    n_reused = sum(r.reused for r in runs)
    con.rule(f"[bold]Table II, GCTDE-UDAN on Cooperative Pursuit[/]: profile {profile.name}")
    con.print(f"{len(runs)} runs x {seeds_text(runs)} seeds on {len(devices)} {devices[0].platform} device(s); "
              f"budget {_hms(profile.budget_s)}; test: {episodes} episodes per model on "
              f"{', '.join(profile.tests)} wolves -> {out}")
    if n_reused:
        con.print(f"{n_reused} of them finished earlier (reused from {store}), "
                  f"{len(runs) - n_reused} to train")
    plan = Table(title="schedule (an episode = max_steps env-steps)")
    for c in ("algorithm", "train wolves", "n_max", "env-steps/update", "updates", "episodes", "updates/episode"):
        plan.add_column(c, justify="right")
    for r in runs:
        sc = schedule(r, profile)
        plan.add_row(NAMES[r.algo], r.train, str(r.n_max), str(sc["env_steps_per_update"]), str(sc["updates"]),
                     f"{sc['episodes']:.0f}", f"{sc['updates_per_episode']:.3g}")
    con.print(plan)

    if args.estimate:
        est = estimate(runs, profile, episodes, con)
        out.mkdir(parents=True, exist_ok=True)
        (out / "estimate.json").write_text(json.dumps({"profile": profile.to_dict(),
                                                       "seeds": {r.algo: r.seeds for r in runs}, **est},
                                                      indent=2, default=_json_default))
        return {"estimate": est}

    out.mkdir(parents=True, exist_ok=True)
    # ---- compile every training and evaluation program of the runs to train first, two at a time
    compiler = Compiler(profile.fast_compile)
    t0 = time.perf_counter()
    programs: dict[int, tuple[Future | None, jax.Array | None]] = {}
    compiled: dict[int, Any] = {}
    jobs: dict[tuple[str, int, str], dict] = {}
    todo = [i for i, r in enumerate(runs) if not r.reused]
    if todo:
        with con.status(f"compiling {len(todo)} training programs and their evaluations ..."):
            for i in sorted(todo, key=lambda i: _COST_ORDER.index(runs[i].algo)):  # longest first
                r = runs[i]
                try:
                    fn, keys = train_program(r.trainer, r.seeds - r.base_seed, r.base_seed)
                    programs[i] = (compiler.submit(fn, keys), keys)
                except Exception as err:  # one broken learner must not stop the others
                    r.status = f"failed to trace: {type(err).__name__}: {err}"
            jobs = _eval_jobs(runs, profile, episodes, compiler)
            for i, (future, _) in programs.items():
                try:
                    compiled[i], runs[i].timing["compile_s"] = future.result()
                except Exception as err:
                    runs[i].status = f"failed to compile: {type(err).__name__}: {err}"
            for job in jobs.values():
                try:
                    job["compiled"], job["compile_s"] = job.pop("future").result()
                except Exception as err:
                    job["compiled"], job["compile_s"], job["error"] = None, 0.0, f"{type(err).__name__}: {err}"
                job["users"] = max(1, sum(r.status == "planned" for r in job["members"]))
    t_compile = time.perf_counter() - t0
    for i in compiled:  # each run's share of the compile phase's wall time (by its programs' compile time)
        r = runs[i]
        r.timing["eval_compile_s"] = sum(j["compile_s"] / j["users"] for j in jobs.values()
                                         if any(m is r for m in j["members"]))
        r.timing["compile_wall_s"] = t_compile * (r.timing["compile_s"] + r.timing["eval_compile_s"]) / max(
            compiler.compile_s, 1e-9)
    if todo:
        con.print(f"compiled {len(compiled)} training and {len(jobs)} evaluation programs in {_hms(t_compile)} "
                  f"({compiler.compile_s:.0f} s of compiling on 2 threads)")

    # ---- train, evaluate and save each run; reuse the finished ones
    stamp = {"versions": versions()} if todo else {}
    measured: dict[str, float] = {r.algo: r.timing.get("train_s", 0.0) for r in runs if r.reused}
    t_eval = 0.0
    for i, r in enumerate(runs):
        tag = f"[{i + 1}/{len(runs)}]"
        if r.reused:
            ret = r.metrics["return"][:, -max(1, r.metrics["return"].shape[1] // 20):].mean()
            con.print(f"{tag} [bold]{r.label}[/]: reused (trained in {_hms(r.timing.get('train_s', 0.0))} at "
                      f"{r.timing.get('env_steps_per_s', 0.0):,.0f} env-steps/s, {r.seeds} seeds), final training "
                      f"return {ret:.2f}")
            continue
        if i not in compiled:
            con.print(f"[bold red]{tag} {r.label} {r.status}[/]")
            continue
        with con.status(f"{tag} training {r.label}: {_seed_range(r)} in one call ..."):
            try:
                params, metrics, timing = run_training(compiled.pop(i), programs[i][1], r.trainer)
                if r.base_seed:
                    extend_run(r, params, metrics, timing, store)
                else:
                    r.params, r.metrics = params, metrics
                    r.timing.update(timing)
                r.status = "done"
            except FloatingPointError as err:
                r.status = f"failed: {err}"
        measured[r.algo] = r.timing.get("train_s", 0.0)
        if r.status == "done":
            evaluate_run(r, jobs, profile, episodes, con, f"{tag} ")
            add_silent(r, profile, episodes, store, con)
            r.timing["eval_s"] = sum(e["eval_s"] for e in r.evals)
            r.timing["wall_s"] = r.timing["compile_wall_s"] + r.timing["train_s"] + r.timing["eval_s"]
            t_eval += r.timing["eval_s"]
            save_run(r, store, profile, episodes, stamp)
        left = [x for x in runs[i + 1:] if x.status == "planned"]
        eta = sum(measured.get(x.algo, 0.0) for x in left)
        unknown = sum(x.algo not in measured for x in left)
        elapsed = time.perf_counter() - t_start
        if r.status == "done":
            ret = r.metrics["return"][:, -max(1, r.metrics["return"].shape[1] // 20):].mean()
            con.print(f"{tag} [bold]{r.label}[/]: {_hms(r.timing['train_s'])}, "
                      f"{r.timing['env_steps_per_s']:,.0f} env-steps/s ({_seed_range(r)}), final training return "
                      f"{ret:.2f}; elapsed {_hms(elapsed)}, ETA {_hms(eta)}"
                      + (f" + {unknown} run(s) not yet timed" if unknown else ""))
        else:
            con.print(f"[bold red]{tag} {r.label} {r.status}[/]")
    compiler.close()

    # ---- every finished run's results, in Table II's order (algorithm, test, training setting, seed)
    for r in runs:  # reused: evaluated again if the test settings changed, else only the test with every code 0
        if r.reused and r.retest:
            con.print(f"{r.label}: evaluating again ({'; '.join(r.retest)})")
            trained = json.loads((store / r.name / "run.json").read_text()).get("versions", {})
            retest_run(r, profile, episodes, store, con)
            t_eval += r.timing["eval_s"]
            save_run(r, store, profile, episodes,
                     {"versions": trained, "retested": {"changed": r.retest, "versions": versions()}})
        elif r.reused:  # saved before the test with every code 0 existed
            add_silent(r, profile, episodes, store, con)
    test_order = [*TESTS, SILENT]
    order = [(ALGOS.index(row["algo"]), test_order.index(row["test"]), k, row["seed"], row)
             for k, r in enumerate(runs) if r.status == "done" for row in r.results]
    results = [o[-1] for o in sorted(order, key=lambda o: o[:4])]
    evals = [e for r in runs if r.status == "done" for e in r.evals]
    skipped = [x for r in runs for x in r.skipped]
    s = summary(results)
    n_new = sum(len(r.results) for r in runs if r.status == "done" and (r.retest or not r.reused))
    con.print(f"evaluated {n_new} (model, test) pairs in {_hms(t_eval)}"
              + (f"; {len(results) - n_new} reused" if len(results) > n_new else ""))

    # ---- tables
    main_table = Table(title=f"Table II: average per-wolf episode reward on 8-20 test wolves (ours: mean ± std over "
                             f"{seeds_text(runs)} seeds; paper)")
    main_table.add_column("algorithm")
    for c in TRAIN_COLUMNS:
        main_table.add_column(f"trained on {c}", justify="right")
    for row in console_rows(results):
        main_table.add_row(*row)
    con.print(main_table)
    gen_rows = generalisation_rows(runs, results, profile.tests)
    gen = Table(title=f"generalisation: the same models on {', '.join(profile.tests)} wolves")
    for c in gen_head(profile.tests):
        gen.add_column(c, justify="right")
    for row in gen_rows:
        gen.add_row(*row)
    con.print(gen)
    silent_table = silent_rows(results)
    if silent_table:
        silent = Table(title="communication at test time: 8-20 wolves with every code 0")
        for c in SILENT_HEAD:
            silent.add_column(c, justify="right")
        for row in silent_table:
            silent.add_row(*row)
        con.print(silent)

    # ---- files
    write_results_csv(out / "results.csv", results)
    write_table(out / "table.md", runs, results, profile, episodes)
    write_curves(out, runs, profile)
    gif = None
    if not args.no_gif:
        best = max(((k, np.mean(v)) for k, v in s.items() if k[2] == "8-20"), key=lambda kv: kv[1], default=None)
        if best is not None:
            (algo, train, _), _ = best
            r = next(x for x in runs if x.algo == algo and x.train == train)
            seed_returns = [x["return"] for x in results if (x["algo"], x["train"], x["test"]) == (algo, train, "8-20")]
            seed = int(np.argmax(seed_returns))
            t0 = time.perf_counter()
            env = _world(profile, TESTS["8-20"], r.n_max)
            from envs_jax.render import frame, save_gif

            with con.status(f"rendering {r.label} (seed {seed}) ..."):
                params = r.params if r.params is not None else load_params(r, store / r.name)
                states = play(r.trainer, _index(params, seed), env, jax.random.key(7), profile.gif_steps,
                              profile.fast_compile)
                frames = save_gif([frame(env, st, cell=4) for st in states], out / "wolves.gif")
            gif = {"file": "wolves.gif", "algo": algo, "train": train, "seed": seed, "steps": len(states) - 1,
                   "frames": frames, "test_return": seed_returns[seed], "wall_s": time.perf_counter() - t0}
            con.print(f"wrote {out / 'wolves.gif'}: {r.label}, seed {seed}, {len(states) - 1} steps")

    wall = time.perf_counter() - t_start
    done = [r for r in runs if r.status == "done"]
    runs_wall = sum(r.timing.get("wall_s", 0.0) for r in done)  # recorded when each was trained
    experiment_wall = runs_wall + (gif["wall_s"] if gif else 0.0)
    algo_info = {}
    for r in runs:
        algo_info.setdefault(r.algo, {"config": _to_dict(r.config), **schedule(r, profile)})
    config = {
        "experiment": "GCTDE-UDAN Table II, Cooperative Pursuit", "command": sys.argv if argv is None else argv,
        "profile": profile.to_dict(), "budget_s": profile.budget_s, "wall_s": wall,
        "within_budget": wall <= profile.budget_s, "runs_wall_s": runs_wall, "experiment_wall_s": experiment_wall,
        "experiment_within_budget": experiment_wall <= profile.budget_s,
        "reused_runs": [r.name for r in runs if r.reused],
        "retested_runs": [r.name for r in runs if r.retest],
        "trained_runs": [r.name for r in done if not r.reused], "seeds": common_seeds(done),
        "seeds_per_algo": {r.algo: r.seeds for r in done}, "base_seed": 0,
        "eval_episodes": episodes,
        "tests": {k: list(v) if isinstance(v, tuple) else v for k, v in TESTS.items() if k in profile.tests},
        "world": {**profile.world, "n_max_train": N_MAX, "n_max_generalisation": N_MAX_GEN},
        "algorithms": algo_info,
        "runs": [{"algo": r.algo, "train": r.train, "n_wolves": r.n_wolves, "n_max": r.n_max, "status": r.status,
                  "reused": r.reused, **r.timing} for r in runs],
        "compile_s": t_compile, "compile_thread_s": compiler.compile_s,
        "evaluations": evals, "skipped": skipped, "gif": gif, "versions": versions(),
        "devices": [str(d) for d in devices], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compilation_cache": None if args.no_cache or args.cache is None else str(args.cache),
        "cpu_count": os.cpu_count(), "load_average_start": load_start, "load_average_end": os.getloadavg(),
        "paper": PAPER,
    }
    (out / "config.json").write_text(json.dumps(config, indent=2, default=_json_default))
    colour = "green" if wall <= profile.budget_s else "red"
    colour_all = "green" if experiment_wall <= profile.budget_s else "red"
    con.print(f"[bold {colour}]total wall time {_hms(wall)}[/] this invocation (budget {_hms(profile.budget_s)}); "
              f"[bold {colour_all}]{_hms(experiment_wall)}[/] summed over the {len(done)} runs' recorded compile, "
              f"training and evaluation times" + (f" ({n_reused} reused)" if n_reused else "")
              + (" and the GIF" if gif else "") + f"; files in {out}")
    return {"out": str(out), "wall_s": wall, "runs_wall_s": runs_wall, "experiment_wall_s": experiment_wall,
            "budget_s": profile.budget_s, "results": results,
            "table": table_rows(results), "generalisation": gen_rows, "gif": gif,
            "runs": [(r.algo, r.train, r.status) for r in runs], "reused": [r.name for r in runs if r.reused]}


def _cli() -> int:
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    if "--xla_cpu_multi_thread_eigen" not in os.environ["XLA_FLAGS"]:  # one thread per seed's device: 5-9% faster
        os.environ["XLA_FLAGS"] += " --xla_cpu_multi_thread_eigen=false"  # updates (measured, full profile)
    argv = sys.argv[1:]
    if not any(a == "--no-cache" or a.startswith("--cache") for a in argv):
        argv = ["--cache", str(DEFAULT_CACHE), *argv]
    try:
        main(argv)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    return 0


if __name__ == "__main__":
    sys.exit(_cli())

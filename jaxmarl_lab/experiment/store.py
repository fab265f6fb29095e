"""The run store: one directory per finished (algorithm, training setting) run, written atomically.

``<out>/runs/<algo>_<setting>/`` holds ``run.json`` (the run's config as :func:`run_config`,
schedule, timings, per-seed test returns, evaluations, skipped tests), ``results.csv`` and
``curves.csv`` (its rows of the experiment's files), ``metrics.npz`` (every training metric,
``[seeds, updates]``, readable by numpy without this package), ``params/`` (every seed's
parameters, leading axis seeds, as an orbax checkpoint through :mod:`jaxmarl_lab.checkpoint`:
the CLI's format, restored against the trainer's parameter shapes with a clear error on any
mismatch) and, with the profile's ``checkpoints``, ``snapshots/`` (the parameters through
training, ``[seeds, checkpoints, ...]``). A run is written to a hidden temporary directory and
renamed when complete, so a killed experiment loses at most the run in progress;
:func:`load_saved` removes the leftovers.

Reuse: a saved run is reused when its :func:`run_config` equals this command's, evaluated again
when only :data:`RETEST_KEYS` differ, extended when it has fewer seeds, and is an error otherwise
(:func:`how_to_reuse`, :func:`config_diff`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console

from jaxmarl_lab import checkpoint
from jaxmarl_lab.experiment.programs import abstract_params, snapshot_updates

__all__ = ["RUNS_DIR", "RUN_FILES", "Run", "config_diff", "how_to_reuse", "load_params", "load_run", "load_saved",
           "load_snapshots", "run_config", "save_run"]

RUNS_DIR = "runs"
RUN_FILES = ("run.json", "results.csv", "curves.csv", "metrics.npz", "params")
RETEST_KEYS = ("eval_episodes", "tests")  # run_config keys a saved run can change by evaluating it again
_UNSET = object()


@dataclass
class Run:
    """One (algorithm, training setting): every seed of it trains in one jitted call."""

    algo: str
    train: str  # the training setting's name ("10", "8-20")
    world: dict  # the training world's overrides (the setting's, over the profile's)
    env: Any  # the training world
    label: str  # "QMIX on 10 wolves"
    config: Any = None
    trainer: Any = None
    seeds: int = 2  # seeds 0 .. seeds - 1
    base_seed: int = 0  # the first seed to train now: > 0 when a saved run of fewer seeds is extended
    params: Any = None  # host numpy pytree, leading axis seeds
    snapshots: Any = None  # the parameters through training (Profile.checkpoints), [seeds, checkpoints, ...]
    metrics: dict[str, np.ndarray] | None = None
    timing: dict[str, float] = field(default_factory=dict)
    status: str = "planned"
    results: list[dict] = field(default_factory=list)  # per seed and test: the greedy return
    evals: list[dict] = field(default_factory=list)  # per test: evaluation timings
    skipped: list[dict] = field(default_factory=list)  # tests the run could not be evaluated on, and why
    reused: bool = False  # finished in an earlier invocation: loaded from ``<out>/runs/<name>/``
    retest: list[str] = field(default_factory=list)  # a reused run's test settings that changed
    selected: bool = True  # asked for by this invocation (else a saved run it includes)

    @property
    def name(self) -> str:
        """The run's directory under ``<out>/runs/``."""
        return f"{self.algo}_{self.train}"


def json_default(x: Any) -> Any:
    """``json.dumps`` fallback: numpy scalars as numbers, tuples and sets as lists, the rest as text."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple | set | frozenset):
        return list(x)
    return str(x)


def plain(x: Any) -> Any:
    """``x`` as it reads back from JSON (tuples are lists)."""
    return json.loads(json.dumps(x, default=json_default))


def config_dict(cfg: Any) -> dict:
    """A learner config as a dict."""
    return cfg.to_dict() if hasattr(cfg, "to_dict") else dataclasses.asdict(cfg)


def run_config(r: Run, profile: Any, episodes: int, experiment: str) -> dict:
    """What a finished run was trained and evaluated with; a saved run is reused only if this is equal."""
    return plain({"experiment": experiment, "profile": profile.name, "world": dict(profile.world), "algo": r.algo,
                  "train": r.train, "train_world": r.world, "learner": config_dict(r.config), "seeds": r.seeds,
                  "base_seed": 0, "eval_episodes": episodes, "tests": list(profile.tests),
                  **({"checkpoints": profile.checkpoints} if profile.checkpoints else {})})


def with_new_defaults(saved: dict, cfg: Any) -> dict:
    """A saved run config whose learner lacks options added since, with those options at the defaults of ``cfg``'s
    class, so that adding an option does not invalidate saved runs; an option whose default is not what the
    learner did before it existed names that behaviour in the class's ``before_added`` (``{"mixing": "global"}``),
    so such a run differs from one made now."""
    if "learner" not in saved:
        return saved
    defaults = {**plain(config_dict(type(cfg)(algo=cfg.algo))), **getattr(type(cfg), "before_added", {})}
    return {**saved, "learner": {**{k: v for k, v in defaults.items() if k not in saved["learner"]},
                                 **saved["learner"]}}


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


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
            missing = [f for f in RUN_FILES if not (d / f).exists()]
            if missing or meta.get("name") != d.name:
                raise ValueError(f"missing {', '.join(missing)}" if missing else "a run.json of another run")
        except (OSError, ValueError) as err:
            console.print(f"[yellow]{d} is not a finished run ({type(err).__name__}: {err}); it is trained again "
                          f"if this invocation plans it[/]")
            continue
        saved[d.name] = meta
    return saved


def save_run(r: Run, store: Path, meta: dict, results_csv: str, curves_csv: str) -> Path:
    """Write a trained and evaluated run to ``store/<name>/`` atomically (a temporary directory, then a rename).

    ``meta`` is ``run.json``'s content (the caller's: config, schedule, timings, results, ...).
    """
    store.mkdir(parents=True, exist_ok=True)
    final, tmp = store / r.name, store / f".{r.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    checkpoint.save(tmp / "params", 0, r.params, {"seeds": r.seeds}, max_to_keep=None)
    if r.snapshots is not None:
        checkpoint.save(tmp / "snapshots", 0, r.snapshots, {"seeds": r.seeds}, max_to_keep=None)
    with (tmp / "metrics.npz").open("wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in r.metrics.items()})
    (tmp / "results.csv").write_text(results_csv)
    (tmp / "curves.csv").write_text(curves_csv)
    meta = {"name": r.name, **meta, "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    (tmp / "run.json").write_text(json.dumps(meta, indent=2, default=json_default))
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


def load_params(r: Run, directory: Path, seeds: int | None = None) -> Any:
    """Every seed's saved parameters (leading axis seeds) as host arrays, in the structure of ``r.trainer``'s."""
    n = r.seeds if seeds is None else seeds
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n, *x.shape), x.dtype), abstract_params(r.trainer))
    try:
        params, _ = checkpoint.restore(directory / "params", like=like)
    except checkpoint.CheckpointError as err:
        raise ValueError(f"{directory}: the saved parameters do not fit the trainer: {err}") from None
    return jax.device_get(params)


def load_snapshots(r: Run, directory: Path, checkpoints: int, seeds: int | None = None) -> Any:
    """Every seed's saved snapshots (``[seeds, checkpoints, ...]``, :attr:`Run.snapshots`) as host arrays."""
    n = r.seeds if seeds is None else seeds
    c = len(snapshot_updates(r.trainer, checkpoints))
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n, c, *x.shape), x.dtype), abstract_params(r.trainer))
    try:
        snaps, _ = checkpoint.restore(directory / "snapshots", like=like)
    except checkpoint.CheckpointError as err:
        raise ValueError(f"{directory}: the saved snapshots do not fit the trainer: {err}") from None
    return jax.device_get(snaps)


def extend_run(r: Run, params: Any, metrics: dict[str, np.ndarray], timing: dict, store: Path,
               snapshots: Any = None, checkpoints: int = 0) -> None:
    """Put the seeds just trained (``base_seed`` on) after the saved run's: parameters, snapshots (of
    ``checkpoints``), metrics and times."""
    def join(a: Any, b: Any) -> Any:
        return jax.tree.map(lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)]), a, b)

    r.params = join(load_params(r, store / r.name, r.base_seed), params)
    if snapshots is not None:
        r.snapshots = join(load_snapshots(r, store / r.name, checkpoints, r.base_seed), snapshots)
    r.metrics = {k: np.concatenate([r.metrics[k], v]) for k, v in metrics.items() if k in r.metrics}
    t = r.timing
    t["extended"] = {"from_seeds": r.base_seed, "to_seeds": r.seeds, "saved_train_s": t.get("train_s", 0.0),
                     "new_train_s": timing["train_s"]}
    t["train_s"] = t.get("train_s", 0.0) + timing["train_s"]
    t["env_steps"] = t.get("env_steps", 0) + timing["env_steps"]
    t["env_steps_per_s"] = timing["env_steps_per_s"]  # of the seeds trained now

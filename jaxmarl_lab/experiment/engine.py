"""Running a declared experiment: plan, resume, compile, train, evaluate, save, report.

    summary = execute(EXPERIMENT, Options(profile="fast"))

Every (algorithm, training setting) is one :class:`~jaxmarl_lab.experiment.store.Run`; its seeds
train in one jitted call. Every training and evaluation program of the runs to train is compiled
first, two at a time, so compile time and env-steps/s are reported apart. Each run is evaluated
and saved as soon as it has trained; a later invocation reuses what is saved (see
:mod:`jaxmarl_lab.experiment.store`). The greedy policy of every seed plays the same episodes of
every test setting; a learner whose parameter shapes depend on the number of slots
(``trainer.info.slot_dependent``) is tested only on worlds with its training world's slots.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console
from rich.table import Table

import envs_jax
from jaxmarl_lab.config import learner_config, parse_overrides
from jaxmarl_lab.curriculum import stage_trainer
from jaxmarl_lab.experiment import outputs
from jaxmarl_lab.experiment.checkpoints import (
    checkpoint_markdown,
    checkpoints_csv,
    evaluate_checkpoints,
    plot_checkpoints,
)
from jaxmarl_lab.experiment.outputs import fmt, hms, seed_rows, seeds_text, summary
from jaxmarl_lab.experiment.programs import (
    Compiler,
    Progress,
    enable_cache,
    eval_program,
    evaluate,
    index,
    play,
    run_eval,
    run_training,
    stack,
    train_program,
)
from jaxmarl_lab.experiment.spec import Experiment, Profile
from jaxmarl_lab.experiment.store import (
    RUNS_DIR,
    Run,
    config_dict,
    config_diff,
    extend_run,
    how_to_reuse,
    json_default,
    load_params,
    load_run,
    load_saved,
    run_config,
    save_run,
    with_new_defaults,
)
from jaxmarl_lab.learners import algorithms, config_class, make_train
from jaxmarl_lab.learners.evaluate import default_cap, episode_draws

__all__ = ["Options", "execute", "plan_runs", "reevaluate"]

ESTIMATE_UPDATES = 16  # updates per algorithm timed by --estimate


@dataclass
class Options:
    """One invocation's choices (the command line's); ``None`` means the profile's."""

    profile: str | None = None
    algos: str | Sequence[str] | None = None
    train: Sequence[str] | None = None  # "[ALGO:]S1,S2": training settings
    seeds: Sequence[str] | None = None  # "[ALGO:]N"
    episodes: int | None = None
    sets: Sequence[str] | None = None  # "[ALGO:]KEY=VALUE"
    out: Path | None = None
    gif: bool = True
    estimate: bool = False
    cache: Path | None = None
    fresh: bool = False
    progress: bool = True
    command: list[str] | None = None


# ----------------------------------------------------------------------------------------------- parsing


def parse_algos(exp: Experiment, text: str | Sequence[str] | None, available: Sequence[str] | None = None,
                console: Console | None = None) -> list[str]:
    """The algorithms to run, in the table's order. ``None``: every declared one that is registered.

    Unknown names raise ``ValueError``; a declared one that is not registered is reported and dropped.
    """
    available = list(algorithms() if available is None else available)
    declared = exp.algo_names
    if text is None:
        return [a for a in declared if a in available]
    names = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if not names:
        raise ValueError("no algorithm given; choose from " + ", ".join(declared))
    bad = [a for a in names if a not in declared]
    if bad:
        raise ValueError(f"unknown algo(s) {', '.join(map(repr, bad))}; choose from {', '.join(declared)}")
    for a in (a for a in names if a not in available):
        (console or Console(stderr=True)).print(
            f"[bold yellow]{a} is not available[/]: jaxmarl_lab.learners has no algorithm {a!r} registered yet "
            f"(registered: {', '.join(available)}); skipping it")
    chosen = [a for a in declared if a in names and a in available]
    if not chosen:
        raise ValueError(f"none of the requested algorithms ({', '.join(names)}) is available")
    return chosen


def _target(exp: Experiment, item: str, flag: str) -> tuple[str | None, str]:
    """``"algo:rest"`` -> ``(algo, rest)``; ``"rest"`` -> ``(None, rest)``; an unknown algo raises."""
    target, sep, rest = item.partition(":")
    if sep and "=" not in target:
        if target not in exp.algo_names:
            raise ValueError(f"{flag} {item!r}: unknown algo {target!r}; choose from {', '.join(exp.algo_names)}")
        return target, rest
    return None, item


def parse_train(exp: Experiment, items: Sequence[str] | None, profile: Profile,
                algos: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """Training settings per algorithm: the profile's; ``--train S1,S2`` gives every algorithm the ones it
    accepts (``setting_world`` not None; others keep theirs), ``--train ALGO:S1,S2`` that algorithm's."""
    out = {a: tuple(profile.settings.get(a, ())) for a in algos}
    for item in items or []:
        target, rest = _target(exp, item, "--train")
        names = tuple(dict.fromkeys(s.strip() for s in rest.split(",") if s.strip()))
        if not names:
            raise ValueError(f"--train {item!r}: no training setting given")
        hit = False
        for a in [target] if target else algos:
            ok = tuple(s for s in names if exp.setting_world(a, s, False) is not None)
            if target and len(ok) < len(names):
                raise ValueError(f"--train {item!r}: {exp.label(a)} has no training setting "
                                 f"{', '.join(s for s in names if s not in ok)}")
            if ok and a in out:
                out[a], hit = ok, True
        if not hit and not target:
            raise ValueError(f"--train {item!r}: no algorithm of {', '.join(algos)} trains on {', '.join(names)}")
    return out


def _fields(algo: str) -> set[str]:
    return {f.name for f in dataclasses.fields(config_class(algo))}


def parse_sets(exp: Experiment, items: Sequence[str] | None, algos: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``--set key=value`` (every algorithm whose config has ``key``) or ``--set algo:key=value``."""
    out: dict[str, dict[str, Any]] = {a: {} for a in algos}
    for item in items or []:
        target, kv = _target(exp, item, "--set")
        if target is not None and target not in out:
            continue
        targets = [target] if target else list(algos)
        ((key, value),) = parse_overrides([kv]).items()
        hit = [a for a in targets if key in _fields(a)]
        if not hit:
            raise ValueError(f"--set {item!r}: no learner option {key!r} for {', '.join(targets)}")
        for a in hit:
            out[a][key] = value
    return out


def parse_seeds(exp: Experiment, items: Sequence[str] | None, profile: Profile) -> dict[str, int]:
    """Seeds per run of every algorithm: the profile's, ``--seeds N`` (every algorithm) and
    ``--seeds algo:N`` (that one; wins over a plain ``N`` whatever their order)."""
    default, per = profile.seeds, dict(profile.algo_seeds)
    plain, named = None, {}
    for item in items or []:
        target, sep, value = str(item).rpartition(":")
        if sep and target not in exp.algo_names:
            raise ValueError(f"--seeds {item!r}: unknown algo {target!r}; choose from {', '.join(exp.algo_names)}")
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
    return {a: named.get(a, per.get(a, default)) for a in exp.algo_names}


# ----------------------------------------------------------------------------------------------- plan


def world(exp: Experiment, profile: Profile, overrides: dict) -> Any:
    """The experiment's world with the profile's overrides, then ``overrides``."""
    return envs_jax.make(exp.world_name, **{**profile.world, **overrides})


def learner(exp: Experiment, algo: str, profile: Profile, sets: dict[str, Any], setting: str | None = None) -> Any:
    """The learner config of ``algo``: the world's preset, the profile's options (those it has), the training
    setting's (``Experiment.setting_learner``), ``sets``."""
    known = _fields(algo)
    overrides = {k: v for k, v in profile.learner.get(algo, {}).items() if k in known}
    if setting is not None and exp.setting_learner is not None:
        overrides.update(exp.setting_learner(algo, setting))
    return learner_config(exp.preset or exp.world_name, algo, {**overrides, **sets})


def plan_run(exp: Experiment, algo: str, setting: str, profile: Profile, cfg: Any, seeds: int) -> Run:
    """One run with its trainer: on the setting's world, made wide enough for every test when the
    learner's parameter shapes depend on the number of slots."""
    kwargs = exp.setting_world(algo, setting, False)
    if kwargs is None:
        raise ValueError(f"{exp.label(algo)} has no training setting {setting!r}")
    stages = exp.setting_stages(algo, setting, cfg) if exp.setting_stages is not None else None
    if stages:  # a curriculum: the run's own world is its last stage's
        base = dict(kwargs)
        trainer = stage_trainer(cfg, stages, lambda e: world(exp, profile, {**base, **e}), {"setting": setting})
        kwargs = {**base, **stages[-1].env}
        return Run(algo, setting, kwargs, world(exp, profile, kwargs), f"{exp.label(algo)} on {setting} {exp.unit}",
                   cfg, trainer, seeds)
    env = world(exp, profile, kwargs)
    trainer = make_train(cfg, env)
    if trainer.info.slot_dependent:
        wide = exp.setting_world(algo, setting, True)
        if wide != kwargs:
            kwargs, env = wide, world(exp, profile, wide)
            trainer = make_train(cfg, env)
    return Run(algo, setting, dict(kwargs), env, f"{exp.label(algo)} on {setting} {exp.unit}", cfg, trainer, seeds)


def plan_runs(exp: Experiment, algos: Sequence[str], profile: Profile, settings: dict[str, tuple[str, ...]] | None,
              sets: dict[str, dict[str, Any]], seeds: dict[str, int] | None = None) -> list[Run]:
    """Every run of the experiment with its config, trainer and seeds (default: the profile's); nothing is
    compiled yet."""
    runs = []
    for algo in algos:
        n = profile.seeds_of(algo) if seeds is None else seeds[algo]
        for s in (profile.settings.get(algo, ()) if settings is None else settings[algo]):
            runs.append(plan_run(exp, algo, s, profile, learner(exp, algo, profile, sets.get(algo, {}), s), n))
    return runs


def episode_steps(env: Any) -> int:
    """Env-steps of one episode on the curves' axis: the world's ``max_steps``."""
    return int(default_cap(env))


def schedule(r: Run) -> dict[str, float]:
    """Updates, env-steps per update, episodes and updates per episode of one run."""
    tr = r.trainer
    spu, updates = int(tr.steps_per_update), int(tr.num_updates)
    ep = episode_steps(tr.base)
    grad = int(getattr(r.config, "grad_steps", 1))
    return {"updates": updates, "env_steps_per_update": spu, "env_steps": updates * spu,
            "episodes": updates * spu / ep, "updates_per_episode": ep / spu, "grad_steps_per_episode": grad * ep / spu}


def test_world(exp: Experiment, r: Run, profile: Profile, name: str, extra: dict | None = None) -> Any:
    """The world of test ``name`` for run ``r``: the test's (over the run's training world for a test of its
    ``own``; ``extra`` over both), with at least the training world's slots."""
    spec = exp.test(name)
    kwargs = {**(r.world if spec.own else {}), **spec.world, **(extra or {})}
    if exp.slots_key in kwargs:
        kwargs[exp.slots_key] = max(int(kwargs[exp.slots_key]), int(r.env.n_max))
    return world(exp, profile, kwargs)


def eval_targets(exp: Experiment, r: Run, profile: Profile) -> list[tuple[str, Any, Any | None]]:
    """``(test, test world, trainer acting on it or None)`` per test setting of the profile; None where the
    learner's parameter shapes depend on the slots and the test world has other slots than the training one."""
    out, trainers = [], {r.env.n_max: r.trainer}
    for name in profile.tests:
        env = test_world(exp, r, profile, name)
        if env.n_max not in trainers and not r.trainer.info.slot_dependent:
            trainers[env.n_max] = make_train(r.config, env)
        out.append((name, env, trainers.get(env.n_max)))
    return out


def wants_metrics(exp: Experiment, test: str) -> bool:
    """Whether the evaluation of ``test`` (a test or a variant's name) keeps every episode's return and world
    metrics (``per_episode``): the test has cells, or the main table reads a world metric on it, or a metric
    table reads it, or it is the main table's test and the experiment draws maps (:attr:`Experiment.maps`)."""
    return (bool(exp.test(test).cells) or (exp.table.metric != "return" and test == exp.table.test)
            or any(m.test == test for m in exp.metric_tables) or (bool(exp.maps) and test == exp.table.test))


def episode_rows(algo: str, train: str, test: str, ret: Any, n_max: int, episodes: int) -> list[dict]:
    """A row per seed from an evaluation's returns ``[seeds]``, or from its per-episode dict (the seed's mean
    return, its mean of every world metric as ``"metrics"`` and its sum over the episodes of every map of the
    world's ``info`` as ``"maps"``, ``{name: [H][W]}``)."""
    if not isinstance(ret, dict):
        return seed_rows(algo, train, test, np.asarray(ret), n_max, episodes)
    per = per_episode_part(ret)
    rows = seed_rows(algo, train, test, per["return"].mean(1), n_max, episodes,
                     {k: v.mean(1) for k, v in per.items() if k != "return"})
    maps = {k[len("map/"):]: np.asarray(v) for k, v in ret.items() if k.startswith("map/")}
    for sd, row in enumerate(rows):
        if maps:
            row["maps"] = {k: v[sd].tolist() for k, v in maps.items()}
    return rows


def per_episode_part(ret: dict) -> dict[str, np.ndarray]:
    """The per-episode entries ``[seeds, episodes]`` of an evaluation's dict (its maps left out)."""
    return {k: np.asarray(v) for k, v in ret.items() if not k.startswith("map/")}


def test_rows(exp: Experiment, r: Run, test: str, ret: Any, env: Any, episodes: int) -> list[dict]:
    """``results`` rows of a run's seeds on ``test`` from the evaluation's returns: ``[seeds]``, or (where
    :func:`wants_metrics`) the per-episode ``{"return": [seeds, episodes], metric: [seeds, episodes], ...}``,
    whose rows are the test's per-seed means (``"metrics"``: every world metric's), for a test with cells plus
    one per seed and cell (``"cell": {field: value}``, ``episodes``: that cell's episodes, ``"metrics"``: the
    cell's mean of every world metric), the cells read from the draws."""
    rows = episode_rows(r.algo, r.train, test, ret, env.n_max, episodes)
    for name, per_seed in train_summary(exp, r).items():
        for row in rows:
            row.setdefault("metrics", {})[name] = float(per_seed[row["seed"]])
    spec = exp.test(test)
    if not spec.cells or not isinstance(ret, dict):
        return rows
    per = per_episode_part(ret)
    draws = {k: np.asarray(v) for k, v in episode_draws(env, jax.random.key(spec.seed), episodes, spec.cells).items()}
    keys = np.stack([draws[f] for f in spec.cells], -1)
    for cell in sorted({tuple(int(v) for v in k) for k in keys}):
        inside = (keys == cell).all(-1)
        where = dict(zip(spec.cells, cell, strict=True))
        means = {k: v[:, inside].mean(1) for k, v in per.items()}
        for sd in range(len(means["return"])):
            rows.append({"algo": r.algo, "train": r.train, "seed": sd, "test": test,
                         "return": float(means["return"][sd]), "n_max": env.n_max, "episodes": int(inside.sum()),
                         "cell": where, "metrics": {k: float(v[sd]) for k, v in means.items() if k != "return"}})
    return rows


def train_summary(exp: Experiment, r: Run) -> dict[str, np.ndarray]:
    """``{"train/<name>": [seeds]}``: each seed's mean over the last tenth of its updates of every trainer metric of
    :attr:`Experiment.train_metrics` that the run reports (``results.csv`` columns)."""
    out = {}
    for name in exp.train_metrics:
        if name in (r.metrics or {}):
            v = np.asarray(r.metrics[name], np.float64)  # [seeds, updates]
            out[f"train/{name}"] = v[:, -max(1, v.shape[1] // 10):].mean(1)
    return out


def _metric_readers(exp: Experiment) -> list[tuple[str, str, str, bool]]:
    """``(what, metric, test, on cell rows)`` of every table that reads a world metric."""
    out = [(f"cell table {c.name!r}", c.metric, c.test, True) for c in exp.cell_tables if c.metric != "return"]
    if exp.table.metric != "return":
        out.append(("the main table (TableSpec.metric)", exp.table.metric, exp.table.test, False))
    out += [(f"metric table {m.name!r}", metric, m.test, False) for m in exp.metric_tables for _, metric in m.rows]
    return out


def missing_metrics(exp: Experiment, results: list[dict]) -> list[str]:
    """The world metrics that the experiment's tables read and some of a run's rows they read lack: cell tables
    the cell rows, the main and metric tables their test's rows."""
    lacking = set()
    for _, metric, test, cell in _metric_readers(exp):
        rows = [x for x in results if ("cell" in x) == cell and x["test"] == test]
        if any(metric not in x.get("metrics", {}) for x in rows):
            lacking.add(metric)
    for name in exp.maps:  # the maps: on the main table's test rows
        if any(name not in x.get("maps", {}) for x in results if "cell" not in x and x["test"] == exp.table.test):
            lacking.add(name)
    return sorted(lacking)


def check_metrics_known(exp: Experiment, env: Any) -> None:
    """Raise ``ValueError`` where a table or a curve reads a metric the world does not report, or the experiment
    draws a map that is not one of the world's."""
    maps = {k for k, v in env.info_spec().items() if getattr(v, "ndim", None) == 2}
    for name in exp.maps:
        if name not in maps:
            raise ValueError(f"experiment {exp.name!r}: maps names {name!r}, which world {exp.world_name!r} does not "
                             f"report as a 2-D info entry (its maps: {', '.join(sorted(maps)) or 'none'})")
    known = {k for k, v in env.info_spec().items() if getattr(v, "ndim", None) == 0}
    wanted = [(what, metric) for what, metric, _, _ in _metric_readers(exp)]
    wanted += [("curve_metrics", part) for n in exp.curve_metrics if not n.startswith("train/")
               for part in n.split("/") if part != "team_return"]
    for where, name in wanted:
        if name not in known:
            raise ValueError(f"experiment {exp.name!r}: {where} reads metric {name!r}, which world "
                             f"{exp.world_name!r} does not report (its scalar metrics: "
                             f"{', '.join(sorted(known)) or 'none'})")


def _models(ret: Any) -> int:
    """How many models an evaluation's output holds (its returns' first axis)."""
    return len(ret["return"] if isinstance(ret, dict) else ret)


def _shape_skip(r: Run, test: str, env: Any) -> dict:
    return {"algo": r.algo, "train": r.train, "test": test,
            "why": f"parameter shapes depend on the number of slots ({r.env.n_max} -> {env.n_max})"}


def _job_key(exp: Experiment, r: Run, test: str) -> tuple:
    """What an evaluation program depends on: the algorithm and its learner options (a setting's own options,
    ``setting_learner``, may change its networks), the training world's slots and observations, the test and
    the test world's overrides (a test of the run's ``own`` world differs per training setting)."""
    spec = exp.test(test)
    world = {**(r.world if spec.own else {}), **spec.world}
    config = json.dumps(dataclasses.asdict(r.config), sort_keys=True, default=str) if r.config is not None else ""
    return (r.algo, config, r.env.n_max, tuple(r.env.obs_shape), test,
            json.dumps(world, sort_keys=True, default=str))


def _eval_jobs(exp: Experiment, runs: list[Run], profile: Profile, episodes: int,
               compiler: Compiler) -> dict[tuple, dict]:
    """Submit one evaluation program of a run's seeds per :func:`_job_key` of the runs to train and the tests.

    Every run with that key is evaluated with it on its own, right after its training (so that a finished run
    can be saved). Tests its parameters cannot act on go to ``skipped``.
    """
    jobs: dict[tuple, dict] = {}
    groups: dict[tuple, tuple[str, Any, Any, list[Run]]] = {}  # key -> (test, test world, trainer, runs)
    for r in (r for r in runs if r.status == "planned"):
        keys = {test: _job_key(exp, r, test) for test in profile.tests}
        missing = [k for k in keys.values() if k not in groups]
        for test, env, trainer in (eval_targets(exp, r, profile) if missing else ()):
            groups.setdefault(keys[test], (test, env, trainer, []))
        for k in keys.values():
            groups[k][3].append(r)
    order = exp.algo_names[::-1]  # the paper's method last in the table, first to compile: usually the longest
    for key, (test, env, trainer, members) in sorted(groups.items(), key=lambda g: order.index(g[0][0])):
        algo = members[0].algo
        if trainer is None:
            for r in members:
                r.skipped.append(_shape_skip(r, test, env))
            continue
        try:
            fn, args = eval_program(trainer, env, episodes, members[0].seeds, wants_metrics(exp, test))
            future = compiler.submit(fn, *args)
        except Exception as err:
            for r in members:
                r.skipped.append({"algo": algo, "train": r.train, "test": test,
                                  "why": f"evaluation failed to trace: {type(err).__name__}: {err}"})
            continue
        jobs[key] = {"algo": algo, "test": test, "env": env, "members": members, "future": future}
    return jobs


def evaluate_run(exp: Experiment, r: Run, jobs: dict[tuple, dict], profile: Profile, episodes: int,
                 console: Console, prefix: str = "") -> None:
    """Every seed of a trained run on each test setting with the compiled programs of :func:`_eval_jobs`."""
    for test in profile.tests:
        job = jobs.get(_job_key(exp, r, test))
        if job is None:  # skipped when the programs were traced
            continue
        if job.get("compiled") is None:
            r.skipped.append({"algo": r.algo, "train": r.train, "test": test,
                              "why": f"evaluation failed to compile: {job.get('error')}"})
            continue
        with console.status(f"{prefix}evaluating {r.label} on test {test} ..."):
            ret, t_eval = run_eval(job["compiled"], r.params, exp.test(test).seed)
        r.evals.append({"algo": r.algo, "train": r.train, "test": test, "n_max": job["env"].n_max,
                        "models": _models(ret), "compile_s": job["compile_s"] / job.get("users", 1), "eval_s": t_eval})
        r.results.extend(test_rows(exp, r, test, ret, job["env"], episodes))


def _params(r: Run, store: Path) -> Any:
    if r.params is None:
        r.params = load_params(r, store / r.name)
    return r.params


def add_variants(exp: Experiment, r: Run, profile: Profile, episodes: int, store: Path, console: Console) -> None:
    """Add to a finished run's results its seeds under every variant that applies to its learner (the
    same models and episodes as the variant's base test). Nothing for runs that have these rows already."""
    if not profile.variants or r.status != "done":
        return
    for v in exp.variants:
        cfg = v.config(r.config)
        if cfg is None or v.test not in profile.tests or any(x["test"] == v.name for x in r.results):
            continue
        env = test_world(exp, r, profile, v.test)
        with console.status(f"evaluating {r.label} on test {v.name} ..."):
            ret, _ = evaluate(make_train(cfg, env), _params(r, store), env, episodes, exp.test(v.test).seed,
                              profile.fast_compile, wants_metrics(exp, v.name))
        r.results.extend(test_rows(exp, r, v.name, ret, env, episodes))


def retest_run(exp: Experiment, r: Run, profile: Profile, episodes: int, store: Path, console: Console) -> None:
    """Evaluate a saved run again on this invocation's tests and test episodes; its training is kept."""
    t = r.timing
    train_compile = t.get("compile_wall_s", 0.0) * t.get("compile_s", 0.0) / max(
        t.get("compile_s", 0.0) + t.get("eval_compile_s", 0.0), 1e-9)
    params = _params(r, store)
    r.results, r.evals, r.skipped = [], [], []
    for test, env, trainer in eval_targets(exp, r, profile):
        if trainer is None:
            r.skipped.append(_shape_skip(r, test, env))
            continue
        with console.status(f"evaluating {r.label} again on test {test} ({episodes} episodes) ..."):
            ret, tm = evaluate(trainer, params, env, episodes, exp.test(test).seed, profile.fast_compile,
                               wants_metrics(exp, test))
        r.evals.append({"algo": r.algo, "train": r.train, "test": test, "n_max": env.n_max, "models": _models(ret),
                        **tm})
        r.results.extend(test_rows(exp, r, test, ret, env, episodes))
    add_variants(exp, r, profile, episodes, store, console)
    t["eval_compile_s"] = sum(e["compile_s"] for e in r.evals)
    t["compile_wall_s"] = train_compile + t["eval_compile_s"]
    t["eval_s"] = sum(e["eval_s"] for e in r.evals)
    t["wall_s"] = t["compile_wall_s"] + t.get("train_s", 0.0) + t["eval_s"]


# ----------------------------------------------------------------------------------------------- resuming


def _save(exp: Experiment, r: Run, store: Path, profile: Profile, episodes: int, stamp: dict | None = None) -> None:
    leaves = jax.tree.leaves(r.params)
    steps = episode_steps(r.env)
    meta = {"algo": r.algo, "train": r.train, "world": r.world, "status": r.status,
            "config": run_config(r, profile, episodes, exp.name), "schedule": schedule(r), "timing": r.timing,
            "results": r.results, "evaluations": r.evals, "skipped": r.skipped,
            "params": {"leaves": len(leaves), "tree": str(jax.tree.structure(r.params))}, **(stamp or {})}
    save_run(r, store, meta, outputs.results_csv(r.results), outputs.CURVES_HEAD + outputs.curve_rows(r, steps))


def _seed_range(r: Run) -> str:
    new = r.seeds - r.base_seed
    if not r.base_seed:
        return f"{new} seeds"
    return f"{new} more seed(s), {r.base_seed}-{r.seeds - 1} ({r.base_seed} saved)"


def _column_order(exp: Experiment, r: Run) -> tuple[int, str]:
    cols = exp.table.columns
    return (cols.index(r.train) if r.train in cols else len(cols), r.train)


def resume(exp: Experiment, runs: list[Run], profile: Profile, episodes: int, set_items: Sequence[str] | None,
           out: Path, fresh: bool, console: Console, seeds: dict[str, int] | None = None) -> list[Run]:
    """Every run of the outputs: this invocation's ``runs`` and the finished runs saved under ``<out>/runs``.

    A saved run whose :func:`run_config` equals this command's is reused; one outside this
    invocation's algorithms and settings joins the tables when it equals what this command would
    give it (``--set`` as if its algorithm were asked for); one that differs only in its test
    settings is evaluated again; one with fewer seeds is extended (only the missing seeds train);
    any other difference raises ``ValueError`` naming the run and the keys. ``fresh`` discards them.
    """
    store = out / RUNS_DIR
    if fresh:
        if store.is_dir():
            shutil.rmtree(store)
        return runs
    saved = load_saved(store, console)
    if not saved:
        return runs
    available = [a for a in exp.algo_names if a in algorithms()]
    sets_all = parse_sets(exp, set_items, available)
    by_name = {r.name: r for r in runs}
    errors, pairs, extra = [], [], []
    for name, meta in saved.items():
        r = by_name.get(name)
        if r is None:
            algo, train = meta.get("algo"), str(meta.get("train"))
            if algo not in available:
                console.print(f"[yellow]{store / name}: algorithm {algo!r} is not available; left out[/]")
                continue
            try:
                cfg = learner(exp, algo, profile, sets_all.get(algo, {}), train)
                n = profile.seeds_of(algo) if seeds is None else seeds[algo]
                r = plan_run(exp, algo, train, profile, cfg, n)
            except ValueError as err:
                errors.append(f"{store / name}: not a run of experiment {exp.name}, profile {profile.name} ({err})")
                continue
            r.selected = False
            extra.append(r)
        saved_cfg, now = with_new_defaults(meta.get("config", {}), r.config), run_config(r, profile, episodes, exp.name)
        how = how_to_reuse(saved_cfg, now)
        if how == "retrain" or (how == "extend" and not r.selected):  # add seeds only to the runs asked for
            errors.append(f"{store / name}: {'; '.join(config_diff(saved_cfg, now))}")
        else:
            r.retest = config_diff(saved_cfg, now) if how == "retest" else []
            lacking = missing_metrics(exp, meta.get("results", []))
            if how == "reuse" and lacking:  # saved before these metrics were recorded
                r.retest = [f"its results lack the metric(s) {', '.join(lacking)}"]
            pairs.append((r, meta, store / name, how))
    if errors:
        raise ValueError("finished runs in " + str(store) + " were made with other settings than this command's:\n  "
                         + "\n  ".join(errors) + "\npass --fresh to discard the saved runs (or choose another --out)")
    for r, meta, directory, how in pairs:
        load_run(r, meta, directory)
        if how == "extend":  # train the missing seeds now, then evaluate every seed as a fresh run would be
            r.status, r.reused, r.base_seed = "planned", False, int(meta["config"]["seeds"])
            r.results, r.evals, r.skipped = [], [], []
    algos = exp.algo_names
    return sorted([*runs, *extra], key=lambda r: (algos.index(r.algo), not r.selected,
                                                  (0, "") if r.selected else _column_order(exp, r)))


# ----------------------------------------------------------------------------------------------- estimate


def estimate(exp: Experiment, runs: list[Run], profile: Profile, episodes: int, console: Console) -> dict:
    """Time a short run of each algorithm and its evaluations, and extrapolate linearly to the profile.

    Estimate = compile phase (every program's measured compile time over the parallelism measured
    here) + per-update time x updates of every run + evaluation time + the GIF.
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
            short = make_train(cfg, r.env)
            fn, keys = train_program(short, r.seeds)
            job = {"k": k, "trainer": short, "keys": keys, "train": compiler.submit(fn, keys), "evals": []}
            for test, env, trainer in eval_targets(exp, r, profile):
                if trainer is not None:
                    fn_e, args = eval_program(trainer, env, episodes, len(group) * r.seeds, wants_metrics(exp, test))
                    job["evals"].append(compiler.submit(fn_e, *args))
            jobs[algo] = job
        for job in jobs.values():
            job["train"] = job["train"].result()
            job["evals"] = [f.result() for f in job["evals"]]
    wall_compile = time.perf_counter() - t0
    parallel = max(1.0, compiler.compile_s / max(wall_compile, 1e-9))
    compiler.close()
    rows, compile_total, run_total = [], 0.0, 0.0
    for algo, job in jobs.items():
        group = by_algo[algo]
        compiled, t_train_compile = job["train"]
        with console.status(f"timing {job['k']} updates of {exp.label(algo)} ..."):
            params, _, t, _ = run_training(compiled, job["keys"], job["trainer"])
        per_update = t["train_s"] / job["k"]
        full = int(group[-1].trainer.num_updates)
        models = stack([params] * len(group))
        t_eval, t_eval_compile = 0.0, 0.0
        for c, seconds in job["evals"]:
            with console.status(f"timing the evaluations of {exp.label(algo)} ..."):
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
    t = Table(title=f"estimate of the {profile.name} profile ({seeds_text(runs, exp)} seeds; "
                    f"{ESTIMATE_UPDATES} updates timed)")
    for c in ("algorithm", "runs", "updates/run", "compile s", "s/update", "training", "eval compile s", "eval"):
        t.add_column(c, justify="right")
    for row in rows:
        t.add_row(exp.label(row["algo"]), str(row["runs"]), str(row["updates"]), f"{row['compile_s']:.1f}",
                  f"{row['s_per_update']:.3f}", hms(row["train_s"]), f"{row['eval_compile_s']:.1f}",
                  hms(row["eval_s"]))
    console.print(t)
    colour = "green" if total <= profile.budget_s else "red"
    load = os.getloadavg()
    console.print(f"compile phase {hms(compile_total / parallel)} ({compile_total:.0f} s of compiling at the "
                  f"measured parallelism {parallel:.2f}), training + evaluation {hms(run_total)}, GIF ~{gif:.0f} s")
    console.print(f"[bold {colour}]estimated total {hms(total)}[/] (budget {hms(profile.budget_s)}; load average "
                  f"{load[0]:.1f} on {os.cpu_count()} cores)")
    return {"algorithms": rows, "compile_s": compile_total, "compile_parallelism": parallel,
            "train_eval_s": run_total, "gif_s": gif, "total_s": total, "budget_s": profile.budget_s,
            "load_average": load}


# ----------------------------------------------------------------------------------------------- the run


def _progress_printer(r: Run, tag: str, status: Any, con: Console) -> Any:
    """``show(done, total)``: the status line of a training run (updates, env-steps/s, ETA); where the console is
    not a terminal (a log file), the same as a printed line at every tenth of the run."""
    t0 = time.perf_counter()
    seeds = r.seeds - r.base_seed
    spu = int(r.trainer.steps_per_update) * seeds
    printed = [0]

    def show(done: int, total: int) -> None:
        dt = time.perf_counter() - t0
        rate = spu * done / max(dt, 1e-9)
        eta = (total - done) * dt / done if done else float("nan")
        eta_text = hms(eta) if done else "?"
        line = (f"{tag} training {r.label} ({_seed_range(r)} in one call): {done}/{total} updates, "
                f"{rate:,.0f} env-steps/s, {hms(dt)} elapsed, ETA {eta_text}")
        status.update(line)
        tenth = 10 * done // max(total, 1)
        if not con.is_terminal and tenth > printed[0]:
            printed[0] = tenth
            con.print(line)

    return show


def _compile_all(exp: Experiment, runs: list[Run], profile: Profile, episodes: int, con: Console,
                 progress: Progress | None) -> tuple[dict[int, Any], dict[int, jax.Array], dict, Compiler, float]:
    """Compile every training and evaluation program of the runs to train, two at a time, longest first."""
    compiler = Compiler(profile.fast_compile)
    t0 = time.perf_counter()
    futures, keys, compiled = {}, {}, {}
    jobs: dict[tuple, dict] = {}
    todo = [i for i, r in enumerate(runs) if not r.reused]
    order = exp.algo_names[::-1]
    if todo:
        with con.status(f"compiling {len(todo)} training programs and their evaluations ..."):
            for i in sorted(todo, key=lambda i: order.index(runs[i].algo)):
                r = runs[i]
                try:
                    fn, keys[i] = train_program(r.trainer, r.seeds - r.base_seed, r.base_seed, progress,
                                                profile.checkpoints)
                    futures[i] = compiler.submit(fn, keys[i])
                except Exception as err:  # one broken learner must not stop the others
                    r.status = f"failed to trace: {type(err).__name__}: {err}"
            jobs = _eval_jobs(exp, runs, profile, episodes, compiler)
            for i, future in futures.items():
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
        con.print(f"compiled {len(compiled)} training and {len(jobs)} evaluation programs in {hms(t_compile)} "
                  f"({compiler.compile_s:.0f} s of compiling on 2 threads)")
    return compiled, keys, jobs, compiler, t_compile


def _final_return(r: Run) -> float:
    ret = r.metrics["return"]
    return float(ret[:, -max(1, ret.shape[1] // 20):].mean())


def _print_tables(exp: Experiment, con: Console, runs: list[Run], results: list[dict], profile: Profile) -> list:
    main = Table(title=f"{exp.table.title} (ours: mean ± 95% CI over {seeds_text(runs, exp)} seeds; paper)")
    main.add_column("algorithm")
    for c in exp.table.columns:
        main.add_column(f"trained on {c}", justify="right")
    for row in outputs.console_rows(exp, results):
        main.add_row(*row)
    con.print(main)
    gen_rows = outputs.generalisation_rows(exp, runs, results, profile.tests)
    gen = Table(title=f"every test setting: {', '.join(profile.tests)}")
    for c in outputs.generalisation_head(profile.tests):
        gen.add_column(c, justify="right")
    for row in gen_rows:
        gen.add_row(*row)
    con.print(gen)
    for name, rows in outputs.variant_rows(exp, results).items():
        t = Table(title=next(v.title for v in exp.variants if v.name == name))
        for c in outputs.variant_head(exp, name):
            t.add_column(c, justify="right")
        for row in rows:
            t.add_row(*row)
        con.print(t)
    return gen_rows


def _gif(exp: Experiment, con: Console, runs: list[Run], results: list[dict], profile: Profile, out: Path,
         store: Path) -> dict | None:
    """The best model's greedy agents on one episode of the table's test (its best seed)."""
    test = exp.table.test
    s = summary(results)
    best = max(((k, np.mean(v)) for k, v in s.items() if k[2] == test), key=lambda kv: kv[1], default=None)
    if best is None:
        return None
    (algo, train, _), _ = best
    r = next(x for x in runs if x.algo == algo and x.train == train)
    seed_returns = [x["return"] for x in results if (x["algo"], x["train"], x["test"]) == (algo, train, test)]
    seed = int(np.argmax(seed_returns))
    t0 = time.perf_counter()
    env = test_world(exp, r, profile, test)
    from envs_jax.render import frame, save_gif

    with con.status(f"rendering {r.label} (seed {seed}) ..."):
        states = play(r.trainer, index(_params(r, store), seed), env, jax.random.key(7), profile.gif_steps,
                      profile.fast_compile)
        frames = save_gif([frame(env, st, cell=4) for st in states], out / exp.gif)
    con.print(f"wrote {out / exp.gif}: {r.label}, seed {seed}, {len(states) - 1} steps")
    return {"file": exp.gif, "algo": algo, "train": train, "seed": seed, "steps": len(states) - 1,
            "frames": frames, "test_return": seed_returns[seed], "wall_s": time.perf_counter() - t0}


def default_out(exp: Experiment) -> Path:
    """``experiments/results/<name>``."""
    return Path("experiments/results") / exp.name


def execute(exp: Experiment, opts: Options, console: Console | None = None) -> dict:
    """Run the experiment; returns a summary (the output paths, rows of the tables, wall time).

    Every run is saved under ``<out>/runs/`` once trained and evaluated; the same command again
    reuses the saved runs (see :func:`resume`) and trains only the missing ones.
    """
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    con = console or Console()
    pname = opts.profile or exp.default_profile
    if pname not in exp.profiles:
        raise ValueError(f"unknown profile {pname!r}; {exp.name} has {', '.join(exp.profiles)}")
    profile = exp.profiles[pname]
    seeds = parse_seeds(exp, opts.seeds, profile)
    episodes = profile.eval_episodes if opts.episodes is None else opts.episodes
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    algos = parse_algos(exp, opts.algos, console=con)
    settings = parse_train(exp, opts.train, profile, algos)
    sets = parse_sets(exp, opts.sets, algos)
    runs = plan_runs(exp, algos, profile, settings, sets, seeds)
    if runs:
        check_metrics_known(exp, runs[0].env)
    out = Path(opts.out) if opts.out is not None else default_out(exp)
    store = out / RUNS_DIR
    if not opts.estimate:
        runs = resume(exp, runs, profile, episodes, opts.sets, out, opts.fresh, con, seeds)
    if opts.cache is not None:
        enable_cache(opts.cache)

    devices = jax.devices()
    n_reused = sum(r.reused for r in runs)
    con.rule(f"[bold]{exp.title}[/]: profile {profile.name}")
    con.print(f"{len(runs)} runs x {seeds_text(runs, exp)} seeds on {len(devices)} {devices[0].platform} device(s); "
              f"budget {hms(profile.budget_s)}; test: {episodes} episodes per model on "
              f"{', '.join(profile.tests)} -> {out}")
    if n_reused:
        con.print(f"{n_reused} of them finished earlier (reused from {store}), {len(runs) - n_reused} to train")
    plan = Table(title="schedule (an episode = max_steps env-steps)")
    for c in ("algorithm", "train", "n_max", "env-steps/update", "updates", "episodes", "updates/episode"):
        plan.add_column(c, justify="right")
    for r in runs:
        sc = schedule(r)
        plan.add_row(exp.label(r.algo), r.train, str(r.env.n_max), str(sc["env_steps_per_update"]),
                     str(sc["updates"]), f"{sc['episodes']:.0f}", f"{sc['updates_per_episode']:.3g}")
    con.print(plan)

    if opts.estimate:
        est = estimate(exp, runs, profile, episodes, con)
        out.mkdir(parents=True, exist_ok=True)
        (out / "estimate.json").write_text(json.dumps({"profile": profile.to_dict(),
                                                       "seeds": {r.algo: r.seeds for r in runs}, **est},
                                                      indent=2, default=json_default))
        return {"estimate": est}

    out.mkdir(parents=True, exist_ok=True)
    progress = Progress() if opts.progress else None
    compiled, keys, jobs, compiler, t_compile = _compile_all(exp, runs, profile, episodes, con, progress)

    # ---- train, evaluate and save each run; reuse the finished ones
    stamp = {"versions": outputs.versions()} if compiled else {}
    measured: dict[str, float] = {r.algo: r.timing.get("train_s", 0.0) for r in runs if r.reused}
    t_eval = 0.0
    for i, r in enumerate(runs):
        tag = f"[{i + 1}/{len(runs)}]"
        if r.reused:
            con.print(f"{tag} [bold]{r.label}[/]: reused (trained in {hms(r.timing.get('train_s', 0.0))} at "
                      f"{r.timing.get('env_steps_per_s', 0.0):,.0f} env-steps/s, {r.seeds} seeds), final training "
                      f"return {_final_return(r):.2f}")
            continue
        if i not in compiled:
            con.print(f"[bold red]{tag} {r.label} {r.status}[/]")
            continue
        with con.status(f"{tag} training {r.label}: {_seed_range(r)} in one call ...") as status:
            try:
                show = _progress_printer(r, tag, status, con) if progress is not None else None
                params, metrics, timing, snaps = run_training(compiled.pop(i), keys[i], r.trainer, progress, show)
                if r.base_seed:
                    extend_run(r, params, metrics, timing, store, snaps, profile.checkpoints)
                else:
                    r.params, r.metrics, r.snapshots = params, metrics, snaps
                    r.timing.update(timing)
                r.status = "done"
            except FloatingPointError as err:
                r.status = f"failed: {err}"
        measured[r.algo] = r.timing.get("train_s", 0.0)
        if r.status == "done":
            evaluate_run(exp, r, jobs, profile, episodes, con, f"{tag} ")
            add_variants(exp, r, profile, episodes, store, con)
            r.timing["eval_s"] = sum(e["eval_s"] for e in r.evals)
            r.timing["wall_s"] = r.timing["compile_wall_s"] + r.timing["train_s"] + r.timing["eval_s"]
            t_eval += r.timing["eval_s"]
            _save(exp, r, store, profile, episodes, stamp)
        left = [x for x in runs[i + 1:] if x.status == "planned"]
        eta = sum(measured.get(x.algo, 0.0) for x in left)
        unknown = sum(x.algo not in measured for x in left)
        elapsed = time.perf_counter() - t_start
        if r.status == "done":
            con.print(f"{tag} [bold]{r.label}[/]: {hms(r.timing['train_s'])}, "
                      f"{r.timing['env_steps_per_s']:,.0f} env-steps/s ({_seed_range(r)}), final training return "
                      f"{_final_return(r):.2f}; elapsed {hms(elapsed)}, ETA {hms(eta)}"
                      + (f" + {unknown} run(s) not yet timed" if unknown else ""))
        else:
            con.print(f"[bold red]{tag} {r.label} {r.status}[/]")
    compiler.close()

    # ---- every finished run's results, in the table's order (algorithm, test, training setting, seed)
    for r in runs:  # reused: evaluated again if the test settings changed, else only the missing variants
        if r.reused and r.retest:
            con.print(f"{r.label}: evaluating again ({'; '.join(r.retest)})")
            trained = json.loads((store / r.name / "run.json").read_text()).get("versions", {})
            retest_run(exp, r, profile, episodes, store, con)
            t_eval += r.timing["eval_s"]
            _save(exp, r, store, profile, episodes,
                  {"versions": trained, "retested": {"changed": r.retest, "versions": outputs.versions()}})
        elif r.reused:
            add_variants(exp, r, profile, episodes, store, con)
    test_order = [*(t.name for t in exp.tests), *(v.name for v in exp.variants)]
    order = [(exp.algo_names.index(row["algo"]), test_order.index(row["test"]), k, row["seed"], row)
             for k, r in enumerate(runs) if r.status == "done" for row in r.results]
    results = [o[-1] for o in sorted(order, key=lambda o: o[:4])]
    cells = [row for row in results if "cell" in row]  # a test's cells (cells.csv, the cell tables)
    results = [row for row in results if "cell" not in row]
    evals = [e for r in runs if r.status == "done" for e in r.evals]
    skipped = [x for r in runs for x in r.skipped]
    n_new = sum(len([x for x in r.results if "cell" not in x]) for r in runs
                if r.status == "done" and (r.retest or not r.reused))
    con.print(f"evaluated {n_new} (model, test) pairs in {hms(t_eval)}"
              + (f"; {len(results) - n_new} reused" if len(results) > n_new else ""))
    gen_rows = _print_tables(exp, con, runs, results, profile)
    t0 = time.perf_counter()
    through = evaluate_checkpoints(exp, runs, profile, store,
                                   lambda r, test, extra: test_world(exp, r, profile, test, extra), con)
    t_through = time.perf_counter() - t0
    if through:
        con.print(f"played {len(through)} (snapshot, match) pairs through training in {hms(t_through)}")

    # ---- files
    done = [r for r in runs if r.status == "done"]
    (out / "results.csv").write_text(outputs.results_csv(results))
    (out / "table.md").write_text(outputs.table_markdown(exp, runs, results, profile, episodes)
                                  + outputs.metric_markdown(exp, results, profile)
                                  + outputs.cell_markdown(exp, cells, profile)
                                  + checkpoint_markdown(exp, through, profile))
    if through:
        (out / "checkpoints.csv").write_text(checkpoints_csv(through))
        plot_checkpoints(out, exp, through, profile)
    for m in exp.metric_tables:
        (out / f"metrics_{m.name}.csv").write_text(outputs.metrics_csv(m, results))
    if cells:
        (out / "cells.csv").write_text(outputs.cells_csv(exp, cells))
        outputs.plot_cells(out, exp, cells, profile)
    if runs:
        outputs.write_maps(out, exp, results, runs[0].env)
    steps = episode_steps(runs[0].env) if runs else 1
    outputs.write_curves(out, exp, runs, profile, steps)
    outputs.write_episode_curves(out, exp, runs, profile, steps)
    gif = _gif(exp, con, runs, results, profile, out, store) if opts.gif else None

    wall = time.perf_counter() - t_start
    runs_wall = sum(r.timing.get("wall_s", 0.0) for r in done)  # recorded when each was trained
    experiment_wall = runs_wall + (gif["wall_s"] if gif else 0.0)
    algo_info = {}
    for r in runs:
        algo_info.setdefault(r.algo, {"config": config_dict(r.config), **schedule(r)})
        if exp.setting_learner is not None:  # the runs' own options where settings have their own
            algo_info[r.algo].setdefault("settings", {})[r.train] = {"config": config_dict(r.config), **schedule(r)}
    config = {
        "experiment": exp.name, "title": exp.title, "command": opts.command if opts.command is not None else sys.argv,
        "profile": profile.to_dict(), "budget_s": profile.budget_s, "wall_s": wall,
        "within_budget": wall <= profile.budget_s, "runs_wall_s": runs_wall, "experiment_wall_s": experiment_wall,
        "experiment_within_budget": experiment_wall <= profile.budget_s,
        "reused_runs": [r.name for r in runs if r.reused], "retested_runs": [r.name for r in runs if r.retest],
        "trained_runs": [r.name for r in done if not r.reused], "seeds": outputs.common_seeds(done),
        "seeds_per_algo": {r.algo: r.seeds for r in done}, "base_seed": 0, "eval_episodes": episodes,
        "tests": {t.name: {**t.world, "seed": t.seed} for t in exp.tests if t.name in profile.tests},
        "world": {"name": exp.world_name, **profile.world}, "algorithms": algo_info,
        "runs": [{"algo": r.algo, "train": r.train, "world": r.world, "n_max": r.env.n_max,
                  "status": r.status, "reused": r.reused, **r.timing} for r in runs],
        "compile_s": t_compile, "compile_thread_s": compiler.compile_s, "checkpoints_s": t_through,
        "evaluations": evals, "skipped": skipped, "gif": gif, "versions": outputs.versions(),
        "devices": [str(d) for d in devices], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compilation_cache": None if opts.cache is None else str(opts.cache), "progress_callbacks": opts.progress,
        "cpu_count": os.cpu_count(), "load_average_start": load_start, "load_average_end": os.getloadavg(),
        "choices": list(exp.choices), "paper": exp.table.paper,
    }
    (out / "config.json").write_text(json.dumps(config, indent=2, default=json_default))
    colour = "green" if wall <= profile.budget_s else "red"
    colour_all = "green" if experiment_wall <= profile.budget_s else "red"
    con.print(f"[bold {colour}]total wall time {hms(wall)}[/] this invocation (budget {hms(profile.budget_s)}); "
              f"[bold {colour_all}]{hms(experiment_wall)}[/] summed over the {len(done)} runs' recorded compile, "
              f"training and evaluation times" + (f" ({n_reused} reused)" if n_reused else "")
              + (" and the GIF" if gif else "") + f"; files in {out}")
    return {"out": str(out), "wall_s": wall, "runs_wall_s": runs_wall, "experiment_wall_s": experiment_wall,
            "budget_s": profile.budget_s, "results": results, "table": outputs.table_rows(exp, results),
            "generalisation": gen_rows, "checkpoints": through, "gif": gif,
            "runs": [(r.algo, r.train, r.status) for r in runs],
            "reused": [r.name for r in runs if r.reused]}


# ----------------------------------------------------------------------------------------------- re-evaluation


def _learner_overrides(meta: dict) -> dict[str, Any]:
    """A saved run's learner config as overrides (tuples come back from JSON as lists)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"]["learner"].items() if k != "algo"}


def reevaluate(exp: Experiment, out: Path, profile: str | None = None, episodes: int = 128, seed: int = 54321,
               console: Console | None = None) -> list[dict[str, Any]]:
    """Rows (as ``results.csv``'s) of every saved run under ``out/runs`` on ``episodes`` new episodes of the
    table's test (and its variants), drawn from ``seed``; no training."""
    con = console or Console()
    prof = exp.profiles[profile or exp.default_profile]
    store = out / RUNS_DIR
    saved = load_saved(store, con)
    if not saved:
        raise ValueError(f"no finished runs under {store}")
    rows = []
    order = lambda item: (exp.algo_names.index(item[1]["algo"]), item[0])  # noqa: E731
    for name, meta in sorted(saved.items(), key=order):
        algo, train = meta["algo"], str(meta["train"])
        cfg = learner(exp, algo, prof, _learner_overrides(meta))
        r = plan_run(exp, algo, train, prof, cfg, meta["config"]["seeds"])
        if r.name != name:
            raise ValueError(f"{store / name}: not a run of profile {prof.name}")
        params = load_params(r, store / name)
        _, env, trainer = next(t for t in eval_targets(exp, r, prof) if t[0] == exp.table.test)
        cases = [(exp.table.test, trainer)] + [(v.name, v.config(r.config)) for v in exp.variants
                                               if v.test == exp.table.test]
        for test, arg in cases:
            if arg is None:
                continue
            tr = arg if test == exp.table.test else make_train(arg, env)
            with con.status(f"{r.label}: {episodes} episodes of test {test}"):
                ret, _ = evaluate(tr, params, env, episodes, seed, prof.fast_compile, wants_metrics(exp, test))
            rows.extend(episode_rows(algo, train, test, ret, env.n_max, episodes))
    return rows


def reevaluation_table(exp: Experiment, rows: list[dict], episodes: int, seed: int) -> Table:
    """The re-evaluation's table: per run, the table's test and each variant (mean ± 95% CI over seeds of the main
    table's metric)."""
    s = summary(rows, exp.table.metric)
    names = [v.name for v in exp.variants if v.test == exp.table.test]
    what = "" if exp.table.metric == "return" else f" of {exp.table.metric}"
    t = Table(title=f"test {exp.table.test}, {episodes} episodes (seed {seed}): mean ± 95% CI over seeds{what}")
    for c in ("algorithm", "trained on", f"test {exp.table.test}", *names):
        t.add_column(c, justify="right")
    for (algo, train, test), v in s.items():
        if test == exp.table.test:
            t.add_row(exp.label(algo), train, fmt(v), *(fmt(s.get((algo, train, n))) for n in names))
    return t

"""List train runs and experiment results with their summaries.

    python -m jaxmarl_lab results                       # runs/, experiments/results/, experiments/published/
    python -m jaxmarl_lab results runs/pursuit_qmix experiments/published/udan_queue --json

A train run directory (``train --out``) holds ``run.json`` and ``results.json`` (a run killed before its end
only ``metrics_seed<i>.jsonl``): one row each, with the greedy and the last training return (mean ± std over
seeds). An experiment's folder (``exp run --out``, ``exp publish``) holds ``config.json``, ``results.csv`` and
``table.md``: its name, profile, number of runs and the first table of ``table.md``. A folder that is neither
lists the run and experiment directories in it. ``--json`` prints ``{"runs": [...], "experiments": [...]}``.
No jax is imported.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

__all__ = ["NotFound", "add_arguments", "collect", "experiment_summary", "main", "run", "run_summary"]

ROOT = Path(__file__).resolve().parents[1]  # the repository, as jaxmarl_lab.experiment.registry.ROOT
DEFAULT = ("runs", "experiments/results", "experiments/published")  # scanned under the cwd and ROOT


class NotFound(Exception):
    """A path that is not a run or experiment directory and holds none (the command exits with 2)."""


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError as err:
        raise NotFound(f"{path} is not valid JSON ({err})") from None


def is_run(d: Path) -> bool:
    """Whether ``d`` is a train run directory."""
    return any((d / n).is_file() for n in ("run.json", "results.json", "metrics_seed0.jsonl"))


def is_experiment(d: Path) -> bool:
    """Whether ``d`` is an experiment's results folder."""
    return not is_run(d) and any((d / n).is_file() for n in ("table.md", "config.json", "results.csv"))


def _stats(values: list[float] | None) -> dict[str, Any]:
    if not values:
        return {"mean": None, "std": None}
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "std": float(v.std())}


def _last_row(path: Path) -> dict:
    lines = [line for line in path.read_text().split("\n")[:-1] if line] if path.is_file() else []
    return json.loads(lines[-1]) if lines else {}


def run_summary(d: Path) -> dict[str, Any]:
    """One train run: env, algo, seeds, updates and env-steps per seed done, greedy and final training returns."""
    res = _json(d / "results.json")
    info = {**_json(d / "run.json"), **res}
    seeds = info.get("seeds") or len(list(d.glob("metrics_seed*.jsonl")))
    last = [_last_row(d / f"metrics_seed{s}.jsonl") for s in range(seeds)]
    train = res.get("final_train_return") or [r["return"] for r in last if "return" in r] or None
    greedy = res.get("greedy_return")
    return {"path": str(d), "kind": "run", "env": info.get("env"), "algo": info.get("algo"), "seeds": seeds,
            "updates": last[0].get("update") if last else None,
            "env_steps": last[0].get("env_steps") if last and last[0] else info.get("learner", {}).get("total_steps"),
            "greedy_return": greedy, **{f"greedy_return_{k}": v for k, v in _stats(greedy).items()},
            "final_train_return": train, **{f"final_train_return_{k}": v for k, v in _stats(train).items()},
            "status": "done" if res else "incomplete"}


def first_table(markdown: str) -> dict[str, Any]:
    """The first heading and the first table of a markdown text: ``{"heading", "columns", "rows"}``."""
    lines = [line.strip() for line in markdown.splitlines()]
    heading = next((line.lstrip("#").strip() for line in lines if line.startswith("#")), "")
    cells = lambda line: [c.strip() for c in line.strip("|").split("|")]
    for i in range(len(lines) - 1):
        if lines[i].startswith("|") and set(lines[i + 1]) <= set("|-: ") and "-" in lines[i + 1]:
            rows = []
            for line in lines[i + 2:]:
                if not line.startswith("|"):
                    break
                rows.append(cells(line))
            return {"heading": heading, "columns": cells(lines[i]), "rows": rows}
    return {"heading": heading, "columns": [], "rows": []}


def experiment_summary(d: Path) -> dict[str, Any]:
    """One experiment's folder: name, title, profile, runs (and how many are done), seeds, main table."""
    cfg = _json(d / "config.json")
    runs = cfg.get("runs", [])
    md = (d / "table.md").read_text() if (d / "table.md").is_file() else ""
    return {"path": str(d), "kind": "experiment", "name": cfg.get("experiment", d.name), "title": cfg.get("title"),
            "profile": cfg.get("profile", {}).get("name"), "runs": len(runs),
            "runs_done": sum(r.get("status") == "done" for r in runs), "seeds": cfg.get("seeds"),
            "table": first_table(md)}


def _scan(d: Path) -> list[Path]:
    """``d`` when it is a run or experiment directory, else those directly in it."""
    if is_run(d) or is_experiment(d):
        return [d]
    children = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")) if d.is_dir() else []
    return [p for p in children if is_run(p) or is_experiment(p)]


def collect(paths: list[str]) -> dict[str, list[dict]]:
    """The summaries of the runs and experiments at ``paths`` (none: the default folders); NotFound for a path
    that is neither and holds none."""
    found: list[Path] = []
    if paths:
        for p in map(Path, paths):
            if not p.exists():
                raise NotFound(f"{p}: no such directory")
            hits = _scan(p)
            if not hits:
                raise NotFound(f"{p} is not a train run directory (run.json, results.json, metrics_seed0.jsonl) "
                               "or an experiment's results (config.json, table.md, results.csv), and holds none")
            found += hits
    else:
        for base in DEFAULT:
            for root in (Path.cwd(), ROOT):
                found += _scan(root / base) if (root / base).is_dir() else []
    unique = list({p.resolve(): p for p in found}.values())
    return {"runs": [run_summary(p) for p in unique if is_run(p)],
            "experiments": [experiment_summary(p) for p in unique if is_experiment(p)]}


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it is in it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path


def _fmt(mean: float | None, std: float | None) -> str:
    return "—" if mean is None else f"{mean:.3f} ± {std:.3f}"


def _print(found: dict[str, list[dict]], con: Console) -> None:
    if found["runs"]:
        t = Table(title="train runs (returns: mean ± std over seeds)")
        for c in ("run", "env", "algo", "seeds", "updates", "env-steps per seed", "greedy return",
                  "final train return", "status"):
            t.add_column(c, justify="left" if c in ("run", "env", "algo", "status") else "right")
        for r in found["runs"]:
            t.add_row(_shown(r["path"]), str(r["env"] or "?"), str(r["algo"] or "?"), str(r["seeds"]),
                      str(r["updates"] or "?"), f"{r['env_steps']:,}" if r["env_steps"] is not None else "?",
                      _fmt(r["greedy_return_mean"], r["greedy_return_std"]),
                      _fmt(r["final_train_return_mean"], r["final_train_return_std"]), r["status"])
        con.print(t)
    for e in found["experiments"]:
        tab = e["table"]
        con.print(f"[bold]experiment {e['name']}[/] ({_shown(e['path'])}): profile {e['profile'] or '?'}, "
                  f"{e['runs']} runs, {e['seeds'] or '?'} seeds")
        if not tab["columns"]:
            con.print("  (no table in table.md)")
            continue
        t = Table(title=tab["heading"] or None)
        for c in tab["columns"]:
            t.add_column(c)
        for row in tab["rows"]:
            t.add_row(*row)
        con.print(t)


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``results`` command's arguments."""
    p.add_argument("paths", nargs="*", metavar="PATH",
                   help=f"run or experiment directories, or folders of them (default: {', '.join(DEFAULT)})")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON instead of tables")
    return p


def run(args: argparse.Namespace) -> dict[str, list[dict]]:
    """Print the summaries of ``args.paths`` (tables or ``--json``) and return them; NotFound as :func:`collect`."""
    found = collect(args.paths)
    if args.json:
        print(json.dumps(found, indent=2))
    else:
        _print(found, Console(width=None if sys.stdout.isatty() else 200))
    if not args.paths and not (found["runs"] or found["experiments"]):
        print(f"no train runs or experiment results in {', '.join(DEFAULT)} (of {Path.cwd()} or {ROOT})",
              file=sys.stderr if args.json else sys.stdout)
    return found


def main(argv: list[str] | None = None) -> dict[str, list[dict]]:
    """``python -m jaxmarl_lab results``: a bad path exits with 2 and a one-line message."""
    p = argparse.ArgumentParser(prog="python -m jaxmarl_lab results", description=__doc__.splitlines()[0])
    add_arguments(p)
    try:
        return run(p.parse_args(argv))
    except NotFound as err:
        print(f"{p.prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None

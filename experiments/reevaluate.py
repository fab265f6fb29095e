"""Re-evaluate the saved runs of ``make exp-pursuit`` on other 8-20 test episodes, without training.

    python -m experiments.reevaluate --episodes 128 --seed 54321      # experiments/results/udan_pursuit
    python -m experiments.reevaluate --out /tmp/p --profile fast --episodes 64

Every finished run under ``<out>/runs/`` is loaded with its saved parameters and every seed's
greedy policy plays the same ``--episodes`` test episodes with 8-20 wolves (drawn from
``--seed``); communicating learners also play them with every code 0. Prints a table (mean ± std
over seeds) and writes ``<out>/reevaluation_<episodes>x<seed>.csv`` (the columns of
``results.csv``). 32 test episodes (the full profile's) leave ~±3 points of episode noise, which
is more than the gap between the leaders of Table II; this is the cheap way to rank them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from experiments import udan_pursuit as exp


def reevaluate(out: Path, profile: str = "full", episodes: int = 128, seed: int = 54321,
               console: Console | None = None) -> list[dict[str, Any]]:
    """Rows (as ``results.csv``'s) of every saved run under ``out/runs`` on ``episodes`` new 8-20 test episodes."""
    con = console or Console()
    prof = exp.PROFILES[profile]
    store = out / exp.RUNS_DIR
    saved = exp.load_saved(store, con)
    if not saved:
        raise ValueError(f"no finished runs under {store}")
    rows = []
    order = lambda item: (exp.ALGOS.index(item[1]["algo"]), int(str(item[1]["train"]).split("-")[0]))  # noqa: E731
    for name, meta in sorted(saved.items(), key=order):  # Table II's order
        algo, train = meta["algo"], str(meta["train"])
        counts = () if algo == "udan" else (int(train),)
        (r,) = exp.plan_runs([algo], prof, counts, {algo: _learner_overrides(meta)})
        if r.name != name:
            raise ValueError(f"{store / name}: not a run of profile {profile}")
        params = exp.load_params(r, store / name)
        env = exp._world(prof, exp.TESTS["8-20"], r.n_max)
        for test, cfg in (("8-20", r.config), (exp.SILENT, exp.silenced(r.config))):
            if cfg is None:
                continue
            with con.status(f"{r.label}: {episodes} test episodes{' with every code 0' if test != '8-20' else ''}"):
                ret, _ = exp.evaluate(exp.make_train(cfg, env), params, env, episodes, seed, prof.fast_compile)
            rows.extend(exp.seed_rows(algo, train, test, ret, env.n_max, episodes))
    return rows


def _learner_overrides(meta: dict) -> dict[str, Any]:
    """The saved run's learner config as ``--set`` overrides (tuples come back from JSON as lists)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"]["learner"].items() if k != "algo"}


def main(argv: list[str] | None = None, console: Console | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(prog="python -m experiments.reevaluate", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=exp.DEFAULT_OUT, help="the experiment's output directory")
    p.add_argument("--profile", choices=sorted(exp.PROFILES), default="full")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--seed", type=int, default=54321, help="draws the test episodes")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    con = console or Console()
    rows = reevaluate(args.out, args.profile, args.episodes, args.seed, con)
    s = exp.summary(rows)
    t = Table(title=f"8-20 wolves, {args.episodes} test episodes (seed {args.seed}): mean ± std over seeds")
    for c in ("algorithm", "trained on", "test 8-20", "every code 0"):
        t.add_column(c, justify="right")
    for (algo, train, test), v in s.items():
        if test == "8-20":
            t.add_row(exp.NAMES[algo], train, exp._fmt(v), exp._fmt(s.get((algo, train, exp.SILENT))))
    con.print(t)
    path = args.out / f"reevaluation_{args.episodes}x{args.seed}.csv"
    exp.write_results_csv(path, rows)
    con.print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:
        sys.exit(f"error: {err}")

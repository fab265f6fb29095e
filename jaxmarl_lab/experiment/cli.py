"""``python -m jaxmarl_lab exp``: list, run and re-evaluate the declared experiments.

    python -m jaxmarl_lab exp list
    python -m jaxmarl_lab exp run pursuit [--profile fast] [--algos qmix,udan] [--set udan:grad_steps=8] ...
    python -m jaxmarl_lab exp run pursuit --estimate        # time short runs, print the profile's estimate
    python -m jaxmarl_lab exp reevaluate pursuit --episodes 128 --seed 54321
    python -m jaxmarl_lab exp publish queue                 # a finished full profile -> experiments/published/

Killed or interrupted? Run the same command again: the finished runs are reused, the rest is trained.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from jaxmarl_lab.experiment import registry
from jaxmarl_lab.experiment.engine import Options, default_out, execute, reevaluate, reevaluation_table
from jaxmarl_lab.experiment.outputs import publish, results_csv
from jaxmarl_lab.experiment.registry import experiments, get
from jaxmarl_lab.experiment.spec import Experiment

__all__ = ["main", "run_parser"]

DEFAULT_CACHE = Path("experiments/results/.jax_cache")


def _directory(text: str) -> Path:
    """A directory argument; an empty one (which would mean the working directory) is refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty directory (use --no-cache for no cache)")
    return Path(text)


def run_parser(prog: str = "python -m jaxmarl_lab exp run", name: bool = True) -> argparse.ArgumentParser:
    """The options of ``exp run``."""
    p = argparse.ArgumentParser(prog=prog, description="run a declared experiment (resumable)")
    if name:
        p.add_argument("name", help="the experiment (python -m jaxmarl_lab exp list)")
    p.add_argument("--profile", help="smoke, fast or full (default: the experiment's, full)")
    p.add_argument("--algos", help="comma-separated subset of the experiment's algorithms (default: every one)")
    p.add_argument("--train", action="append", metavar="[ALGO:]S1,S2",
                   help="training settings, of every algorithm that has them or of ALGO (default: the profile's)")
    p.add_argument("--seeds", action="append", metavar="[ALGO:]N",
                   help="seeds per run, of every algorithm or of ALGO (repeatable; default: the profile's). A saved "
                        "run of fewer seeds trains only the missing ones")
    p.add_argument("--episodes", type=int, help="test episodes per model and test setting")
    p.add_argument("--set", action="append", metavar="[ALGO:]KEY=VALUE", help="learner option (repeatable)")
    p.add_argument("--out", type=Path, help="output directory (default experiments/results/<name>)")
    p.add_argument("--no-gif", action="store_true")
    p.add_argument("--estimate", action="store_true", help="time short runs, print the profile's estimate, exit")
    p.add_argument("--cache", type=_directory, metavar="DIR",
                   help=f"JAX's persistent compilation cache (the command line's default: {DEFAULT_CACHE})")
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress while a run trains (its program then goes into the compilation cache)")
    p.add_argument("--fresh", action="store_true",
                   help="discard the finished runs saved in OUT/runs/ (default: reuse those made with the same "
                        "settings, train the rest)")
    return p


def options(args: argparse.Namespace, argv: list[str]) -> Options:
    """The parsed ``exp run`` command line as :class:`Options`."""
    return Options(profile=args.profile, algos=args.algos, train=args.train, seeds=args.seeds,
                   episodes=args.episodes, sets=args.set, out=args.out, gif=not args.no_gif, estimate=args.estimate,
                   cache=None if args.no_cache else args.cache, fresh=args.fresh, progress=not args.no_progress,
                   command=argv)


def run(exp: Experiment, argv: list[str], console: Console | None = None) -> dict:
    """``exp run`` of one experiment with the command line ``argv`` (without the name)."""
    args = run_parser(name=False).parse_args(argv)
    return execute(exp, options(args, argv), console)


def _list(console: Console) -> None:
    t = Table(title="declared experiments (python -m jaxmarl_lab exp run NAME [--profile P])")
    for c in ("name", "title", "algorithms", "profiles (budget)", "world"):
        t.add_column(c)
    for name, exp in experiments().items():
        budgets = ", ".join(f"{p.name} ({p.budget_s / 60:g} min)" for p in exp.profiles.values())
        t.add_row(name, exp.title, ", ".join(a.label for a in exp.algos), budgets, exp.world_name)
    console.print(t)


def _reevaluate(argv: list[str], console: Console) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m jaxmarl_lab exp reevaluate",
                                description="the saved models of an experiment on other test episodes, no training")
    p.add_argument("name")
    p.add_argument("--out", type=Path, help="the experiment's output directory (default experiments/results/<name>)")
    p.add_argument("--profile", help="the profile the runs were made with (default: the experiment's)")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--seed", type=int, default=54321, help="draws the test episodes")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    exp = get(args.name)
    out = args.out or default_out(exp)
    rows = reevaluate(exp, out, args.profile, args.episodes, args.seed, console)
    console.print(reevaluation_table(exp, rows, args.episodes, args.seed))
    path = out / f"reevaluation_{args.episodes}x{args.seed}.csv"
    path.write_text(results_csv(rows))
    console.print(f"wrote {path}")
    return rows


def _publish(argv: list[str], console: Console) -> list[Path]:
    p = argparse.ArgumentParser(prog="python -m jaxmarl_lab exp publish",
                                description="copy a finished full profile's results to experiments/published/")
    p.add_argument("name")
    p.add_argument("--out", type=Path, default=None, help="the results folder (default experiments/results/NAME)")
    p.add_argument("--to", type=Path, default=None,
                   help="where to (default experiments/published/<the declaring module>)")
    args = p.parse_args(argv)
    exp = get(args.name)
    dest = args.to or registry.ROOT / "experiments" / "published" / registry.module_of(exp.name)
    files = publish(exp, args.out or default_out(exp), dest)
    console.print(f"published {len(files)} files to {dest}: {', '.join(f.name for f in files)}")
    return files


def setup_xla() -> None:
    """Two host devices (the seeds split over them) and one thread per device (faster updates here)."""
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    if "--xla_cpu_multi_thread_eigen" not in os.environ["XLA_FLAGS"]:
        os.environ["XLA_FLAGS"] += " --xla_cpu_multi_thread_eigen=false"


def main(argv: list[str] | None = None, console: Console | None = None) -> object:
    """``exp list | run NAME ... | reevaluate NAME ...``; a bad command line exits with its error."""
    argv = list(sys.argv[1:] if argv is None else argv)
    con = console or Console()
    usage = "usage: python -m jaxmarl_lab exp {list,run,reevaluate,publish} ..."
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return None
    command, rest = argv[0], argv[1:]
    try:
        if command == "list":
            return _list(con)
        if command == "run":
            if not rest or rest[0].startswith("-"):
                run_parser().parse_args(rest)  # prints the usage
                raise SystemExit(2)
            args = rest[1:]
            if not any(a == "--no-cache" or a.startswith("--cache") for a in args):
                args = ["--cache", str(DEFAULT_CACHE), *args]
            return run(get(rest[0]), args, con)
        if command == "reevaluate":
            return _reevaluate(rest, con)
        if command == "publish":
            return _publish(rest, con)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    raise SystemExit(f"{usage}\nunknown command {command!r}")

"""What an experiment writes: ``results.csv``, ``table.md`` (ours beside the paper's), ``curves.png``/``.csv``.

Every table is built from result rows ``{algo, train, seed, test, return, n_max, episodes}``
(one per model seed and test setting), so a saved run and a fresh one give the same files.
"""

from __future__ import annotations

import csv
import io
import platform
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from jaxmarl_lab.experiment.spec import Experiment, Profile
from jaxmarl_lab.experiment.store import Run

__all__ = ["CURVES_HEAD", "RESULT_COLUMNS", "console_rows", "curve_rows", "generalisation_rows", "results_csv",
           "seeds_text", "summary", "table_markdown", "table_rows", "variant_rows", "versions", "write_curves"]

RESULT_COLUMNS = ("algo", "train", "seed", "test", "return", "n_max", "episodes")
CURVES_HEAD = "algo,train,seed,update,episodes,return\n"


def fmt(values: Sequence[float] | None) -> str:
    """``"mean ± std"`` over seeds, two decimals (``—`` for nothing)."""
    if values is None or len(values) == 0:
        return "—"
    v = np.asarray(values, np.float64)
    return f"{round(float(v.mean()), 2) + 0.0:.2f} ± {v.std():.2f}"  # + 0.0: no "-0.00"


def hms(s: float) -> str:
    """Seconds as ``m:ss`` or ``h:mm:ss``."""
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def summary(results: list[dict]) -> dict[tuple[str, str, str], list[float]]:
    """``{(algo, train, test): [return of every seed]}``."""
    out: dict[tuple[str, str, str], list[float]] = {}
    for r in results:
        out.setdefault((r["algo"], r["train"], r["test"]), []).append(r["return"])
    return out


def seed_rows(algo: str, train: str, test: str, returns: Any, n_max: int, episodes: int) -> list[dict]:
    """``results.csv`` rows of one model's seeds on one test: ``returns [seeds]``."""
    return [{"algo": algo, "train": train, "seed": sd, "test": test, "return": float(ret), "n_max": n_max,
             "episodes": episodes} for sd, ret in enumerate(np.asarray(returns))]


def common_seeds(runs: Sequence[Run]) -> int:
    """The most common seeds per run of the runs' algorithms (the smaller on a tie; 0 without runs)."""
    counts = list({r.algo: r.seeds for r in runs}.values()) or [0]
    return max(sorted(set(counts)), key=counts.count)


def seeds_text(runs: Sequence[Run], exp: Experiment) -> str:
    """The runs' seeds per run: ``"2"``, or ``"2 (GCTDE-UDAN: 4)"`` for algorithms with another count."""
    per = {r.algo: r.seeds for r in runs}
    common = common_seeds(runs)
    other = [f"{exp.label(a)}: {n}" for a, n in per.items() if n != common]
    return f"{common}" + (f" ({', '.join(other)})" if other else "")


def _rows(exp: Experiment, results: list[dict], cells) -> list[list[str]]:
    """The paper table's rows: per algorithm, ``cells(ours, paper)`` for every training column."""
    s = summary(results)
    rows = []
    for a in exp.algos:
        row = [a.label]
        for col in exp.table.columns:
            paper = exp.table.paper.get(a.name, {}).get(col)
            row += cells(s.get((a.name, col, exp.table.test)), paper)
        rows.append(row)
    return rows


def paper_text(paper: float | str) -> str:
    """A cell of the paper's table: its number, or its words where the paper gives no number (a figure)."""
    return paper if isinstance(paper, str) else f"{paper:g}"


def table_rows(exp: Experiment, results: list[dict]) -> list[list[str]]:
    """The paper table's rows for markdown: ours (mean ± std over seeds) and the paper's, two cells per column."""
    return _rows(exp, results, lambda ours, paper: ["", ""] if paper is None else [fmt(ours), paper_text(paper)])


def console_rows(exp: Experiment, results: list[dict]) -> list[list[str]]:
    """The paper table for the terminal: one cell per training column, ours over the paper's number."""
    return _rows(exp, results,
                 lambda ours, paper: [""] if paper is None else [f"{fmt(ours)}\n[dim]paper {paper_text(paper)}[/]"])


def table_head(exp: Experiment) -> list[str]:
    return ["algorithm"] + [f"{c}: {w}" for c in exp.table.columns for w in ("ours", "paper")]


def generalisation_rows(exp: Experiment, runs: list[Run], results: list[dict], tests: Sequence[str]) -> list[list[str]]:
    """Per run: ours on every test setting (n/a where the parameters cannot take that many slots)."""
    s = summary(results)
    return [[exp.label(r.algo), r.train] + [fmt(s[(r.algo, r.train, t)]) if (r.algo, r.train, t) in s else "n/a"
                                            for t in tests] for r in runs if r.status == "done"]


def generalisation_head(tests: Sequence[str]) -> list[str]:
    return ["algorithm", "trained on"] + [f"test {t}" for t in tests]


def variant_rows(exp: Experiment, results: list[dict]) -> dict[str, list[list[str]]]:
    """Per variant: per run that has it, the base test, the variant and the per-seed difference."""
    s = summary(results)
    out: dict[str, list[list[str]]] = {}
    for v in exp.variants:
        for (algo, train, test), changed in s.items():
            if test != v.name:
                continue
            base = s[(algo, train, v.test)]
            diff = np.asarray(base) - np.asarray(changed)
            out.setdefault(v.name, []).append([exp.label(algo), train, fmt(base), fmt(changed), fmt(diff)])
    return out


def variant_head(exp: Experiment, name: str) -> list[str]:
    v = next(v for v in exp.variants if v.name == name)
    return ["algorithm", "trained on", f"test {v.test}", v.column, v.gain]


def markdown(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def table_markdown(exp: Experiment, runs: list[Run], results: list[dict], profile: Profile, episodes: int) -> str:
    """``table.md``: the paper's table with ours beside it, the generalisation table, the variants' tables."""
    done = [r for r in runs if r.status == "done"]
    head = [f"# {exp.table.title}", ""]
    if profile.note:
        head += [f"**Profile `{profile.name}`: {profile.note}**", ""]
    parts = head + [
        f"Ours: mean ± std over {seeds_text(done, exp)} seed(s) of the greedy policy's {exp.metric} on {episodes} "
        f"test episodes of setting {exp.table.test} (profile `{profile.name}`). {exp.table.caption} — : not run.", "",
        markdown(table_head(exp), table_rows(exp, results)), "",
        *([f"The paper's observations: {' '.join(exp.table.observations)}", ""] if exp.table.observations else []),
        "## Every test setting (same models)", "",
        "n/a: the model's parameter shapes depend on the number of agent slots, so it cannot act on that world.", "",
        markdown(generalisation_head(profile.tests), generalisation_rows(exp, runs, results, profile.tests)), "",
    ]
    for name, rows in variant_rows(exp, results).items():
        v = next(v for v in exp.variants if v.name == name)
        parts += [f"## {v.title}", "", markdown(variant_head(exp, name), rows), ""]
    return "\n".join(parts)


def results_csv(results: list[dict]) -> str:
    """``results.csv``: one row per algorithm, training setting, seed and test setting."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, RESULT_COLUMNS, lineterminator="\r\n")
    w.writeheader()
    for r in results:
        w.writerow({k: r[k] for k in RESULT_COLUMNS})
    return buf.getvalue()


def _curve(r: Run, env_steps_per_episode: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(training return [S, U], episodes [U] at the end of each update, [S, U] whether an episode has ended)``."""
    ret = np.asarray(r.metrics["return"], np.float64)  # [S, U]
    episodes = np.arange(1, ret.shape[1] + 1) * r.trainer.steps_per_update / env_steps_per_episode
    ended = np.cumsum(np.asarray(r.metrics["episodes"]), axis=1) > 0  # the metric means something
    return ret, episodes, ended


def curve_rows(r: Run, env_steps_per_episode: int) -> str:
    """``curves.csv``'s rows of one run (no header): every seed's training return per update, once one has ended."""
    ret, episodes, ended = _curve(r, env_steps_per_episode)
    return "".join(f"{r.algo},{r.train},{s},{u + 1},{episodes[u]:.4f},{ret[s, u]:.6g}\n"
                   for s in range(ret.shape[0]) for u in np.flatnonzero(ended[s]))


def write_curves(out: Path, exp: Experiment, runs: list[Run], profile: Profile, env_steps_per_episode: int) -> None:
    """``curves.png`` (learning curves: mean ± std over seeds) and ``curves.csv`` (the numbers behind them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    buf = io.StringIO()
    buf.write(CURVES_HEAD)
    done = [r for r in runs if r.status == "done"]
    for r in done:
        ret, episodes, ended = _curve(r, env_steps_per_episode)
        buf.write(curve_rows(r, env_steps_per_episode))
        first = int(np.argmax(ended.all(0))) if ended.all(0).any() else ret.shape[1]
        ret, episodes = ret[:, first:], episodes[first:]
        if ret.shape[1] == 0:
            continue
        w = max(1, ret.shape[1] // 50)
        kernel = np.ones(w) / w
        smooth = np.stack([np.convolve(x, kernel, mode="valid") for x in ret])
        x = episodes[w - 1:]
        mean, std = smooth.mean(0), smooth.std(0)
        a = exp.algo(r.algo)
        kw = dict(color=a.colour, linestyle=exp.line_styles.get(r.train, "-"), linewidth=2.2 if a.emphasis else 1.4)
        ax.plot(x, mean, label=f"{a.label} ({r.train})", **kw)
        ax.fill_between(x, mean - std, mean + std, color=a.colour, alpha=0.15, linewidth=0)
    ax.set_xlabel(f"episodes ({env_steps_per_episode} env-steps each)")
    ax.set_ylabel(f"{exp.metric} (training, exploring)")
    ax.set_title(f"{exp.title}, profile {profile.name}: mean ± std over {seeds_text(done, exp)} seeds "
                 "(moving average over 2% of a run)", fontsize=9)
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
    for p in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "flashbax", "numpy", "rich", "matplotlib"):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "missing"
    try:
        root = Path(__file__).resolve().parents[2]
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                           timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = "unknown"
    return out

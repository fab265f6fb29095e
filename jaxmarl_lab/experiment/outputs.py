"""What an experiment writes: ``results.csv``, ``table.md`` (ours beside the paper's), ``curves.png``/``.csv``.

Every table is built from result rows ``{algo, train, seed, test, return, n_max, episodes}``
(one per model seed and test setting; ``"metrics": {name: mean episode sum}`` where the test's world
metrics were asked for), so a saved run and a fresh one give the same files.
"""

from __future__ import annotations

import csv
import io
import json
import platform
import shutil
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from jaxmarl_lab.experiment.spec import CellTable, Experiment, MetricTable, Profile, TableSpec
from jaxmarl_lab.experiment.store import Run

__all__ = ["CURVES_HEAD", "RESULT_COLUMNS", "cell_markdown", "cells_csv", "ci95", "console_rows", "curve_rows",
           "fmt", "generalisation_rows", "metric_markdown", "metrics_csv", "plot_cells", "publish", "results_csv",
           "seeds_text", "summary", "table_markdown", "table_rows", "variant_rows", "versions", "write_curves"]

RESULT_COLUMNS = ("algo", "train", "seed", "test", "return", "n_max", "episodes")
CURVES_HEAD = "algo,train,seed,update,episodes,return\n"


def hms(s: float) -> str:
    """Seconds as ``m:ss`` or ``h:mm:ss``."""
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def value(row: dict, metric: str = "return") -> float | None:
    """A result row's return, or its mean episode sum of the world metric ``metric`` (None where it lacks it)."""
    return row["return"] if metric == "return" else row.get("metrics", {}).get(metric)


def summary(results: list[dict], metric: str = "return") -> dict[tuple[str, str, str], list[float]]:
    """``{(algo, train, test): [return (or ``metric``) of every seed]}``; rows without that metric left out."""
    out: dict[tuple[str, str, str], list[float]] = {}
    for r in results:
        v = value(r, metric)
        if v is not None:
            out.setdefault((r["algo"], r["train"], r["test"]), []).append(v)
    return out


def seed_rows(algo: str, train: str, test: str, returns: Any, n_max: int, episodes: int,
              metrics: dict[str, Any] | None = None) -> list[dict]:
    """``results.csv`` rows of one model's seeds on one test: ``returns [seeds]`` (and ``metrics``: ``{name:
    [seeds]}``, each seed's mean episode sum of a world metric, as the rows' ``"metrics"``)."""
    per = {k: np.asarray(v) for k, v in (metrics or {}).items()}
    return [{"algo": algo, "train": train, "seed": sd, "test": test, "return": float(ret), "n_max": n_max,
             "episodes": episodes, **({"metrics": {k: float(v[sd]) for k, v in per.items()}} if metrics else {})}
            for sd, ret in enumerate(np.asarray(returns))]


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
    s = summary(results, exp.table.metric)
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
    """The paper table's rows for markdown: ours (mean ± 95% CI over seeds) and the paper's, two cells per column."""
    return _rows(exp, results, lambda ours, paper: ["", ""] if paper is None else [fmt(ours), paper_text(paper)])


def console_rows(exp: Experiment, results: list[dict]) -> list[list[str]]:
    """The paper table for the terminal: one cell per training column, ours over the paper's number."""
    return _rows(exp, results,
                 lambda ours, paper: [""] if paper is None else [f"{fmt(ours)}\n[dim]paper {paper_text(paper)}[/]"])


def _compare(ours_a: Sequence[float], ours_b: Sequence[float], paper_a: float, paper_b: float) -> str:
    """Whether ``a`` vs ``b`` in ours keeps the paper's order: ``"holds"``, ``"reversed"`` (each where the difference
    of the means is outside its 95% interval, the two intervals combined in quadrature) or ``"tied"``."""
    diff = float(np.mean(ours_a) - np.mean(ours_b))
    half = float(np.hypot(np.nan_to_num(ci95(ours_a)), np.nan_to_num(ci95(ours_b))))
    if abs(diff) <= half or paper_a == paper_b:
        return "tied"
    return "holds" if (diff > 0) == (paper_a > paper_b) else "reversed"


def ordering_lines(exp: Experiment, results: list[dict]) -> list[str]:
    """Per pair of algorithms with numbers in the paper's table: whether the paper's order holds in ours, in every
    column both have (where we have results), else between each one's best column in the paper."""
    s = summary(results, exp.table.metric)
    t = exp.table
    cells = {a.name: {c: v for c, v in t.paper.get(a.name, {}).items()
                      if isinstance(v, int | float) and (a.name, c, t.test) in s} for a in exp.algos}
    lines = []
    names = [a for a in exp.algo_names if cells[a]]
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            shared = [c for c in t.columns if c in cells[a] and c in cells[b]]
            pairs = [(c, c) for c in shared] or [(max(cells[a], key=cells[a].get), max(cells[b], key=cells[b].get))]
            said = []
            for ca, cb in pairs:
                pa, pb = cells[a][ca], cells[b][cb]
                first, second = (a, b) if pa >= pb else (b, a)
                verdict = _compare(s[(a, ca, t.test)], s[(b, cb, t.test)], pa, pb)
                where = f"on {ca}" if ca == cb else f"({exp.label(a)} {ca}, {exp.label(b)} {cb})"
                said.append(f"{where}: paper {exp.label(first)} ≥ {exp.label(second)}, ours **{verdict}**")
            lines.append(f"* {exp.label(a)} vs {exp.label(b)}: " + "; ".join(said))
    return lines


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
    every = generalisation_rows(exp, runs, results, profile.tests)
    na = any("n/a" in row for row in every)
    parts = head + [
        f"Ours: mean ± 95% confidence interval (Student's t) over {seeds_text(done, exp)} seed(s) of the greedy "
        f"policy's {_label(exp, exp.table)} on {episodes} "
        f"test episodes of setting {exp.table.test} (profile `{profile.name}`). {exp.table.caption} — : not run.", "",
        markdown(table_head(exp), table_rows(exp, results)), "",
        *([f"The paper's observations: {' '.join(exp.table.observations)}", ""] if exp.table.observations else []),
        *(["## Does the paper's order hold?", "",
           "Per pair of algorithms: the paper's order and ours. *holds* / *reversed*: the difference of our means "
           "is outside its 95% interval (the two algorithms' intervals combined in quadrature); *tied*: inside it.", "",
           *ordering_lines(exp, results), ""] if exp.table.ordering else []),
        "## Every test setting (same models)", "",
        *([f"Numbers: the greedy policy's {exp.metric} (mean ± 95% CI over seeds).", ""]
          if exp.table.metric != "return" else []),
        *(["n/a: the model's parameter shapes depend on the number of agent slots, so it cannot act on that "
            "world.", ""] if na else []),
        markdown(generalisation_head(profile.tests), every), "",
    ]
    for name, rows in variant_rows(exp, results).items():
        v = next(v for v in exp.variants if v.name == name)
        parts += [f"## {v.title}", "", markdown(variant_head(exp, name), rows), ""]
    return "\n".join(parts)


def results_csv(results: list[dict]) -> str:
    """``results.csv``: one row per algorithm, training setting, seed and test setting, with a column per world
    metric of the rows that have them (empty in the others)."""
    rows = [r for r in results if "cell" not in r]  # a test's cells go to cells.csv
    metrics = sorted({m for r in rows for m in r.get("metrics", {})})
    buf = io.StringIO()
    w = csv.DictWriter(buf, [*RESULT_COLUMNS, *metrics], restval="", lineterminator="\r\n")
    w.writeheader()
    for r in rows:
        w.writerow({**{k: r[k] for k in RESULT_COLUMNS}, **r.get("metrics", {})})
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------- metric tables


def _metric_columns(exp: Experiment, m: MetricTable, results: list[dict]) -> list[tuple[str, str]]:
    """``(algo, train)`` of every model with results on table ``m``'s test: the algorithms in the experiment's
    order, each one's training settings in the main table's column order (others after)."""
    cols = exp.table.columns
    have = {(r["algo"], r["train"]) for r in results if r["test"] == m.test and "cell" not in r}
    return sorted(have, key=lambda k: (exp.algo_names.index(k[0]), cols.index(k[1]) if k[1] in cols else len(cols),
                                       k[1]))


def metric_markdown(exp: Experiment, results: list[dict], profile: Profile) -> str:
    """The metric tables for ``table.md``: a row per metric, per model ours (mean ± 95% CI over seeds) and the
    paper's number beside it where the paper has that algorithm and training setting."""
    parts: list[str] = []
    for m in exp.metric_tables:
        models = _metric_columns(exp, m, results)
        if not models:
            continue
        head, body = [""], [[label] for label, _ in m.rows]
        per = {metric: summary(results, metric) for _, metric in m.rows}
        for algo, train in models:
            paper = m.paper.get(algo, {}).get(train)
            head += [f"{exp.label(algo)} {train}"] + (["paper"] if paper is not None else [])
            for i, (_, metric) in enumerate(m.rows):
                body[i].append(fmt(per[metric].get((algo, train, m.test))))
                if paper is not None:
                    body[i].append(paper_text(paper[i]) if i < len(paper) else "—")
        seeds = sorted({len(v) for k, v in summary(results).items() if k[2] == m.test and k[:2] in models})
        parts += ["", f"## {m.title}", "",
                  f"Ours: mean ± 95% confidence interval (Student's t) over {'/'.join(map(str, seeds))} seed(s) of "
                  f"each row's episode sum under the greedy policy, over the test {m.test}'s episodes (profile "
                  f"`{profile.name}`). {m.caption} "
                  f"— : not reported.", "", markdown(head, body), ""]
        if m.observations:
            parts += [f"The paper's observations: {' '.join(m.observations)}", ""]
    return "\n".join(parts)


def metrics_csv(m: MetricTable, results: list[dict]) -> str:
    """``metrics_<name>.csv``: per algorithm, training setting, seed and row of table ``m``, the seed's mean
    episode sum of the row's metric on the table's test (rows without that metric left out)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(["algo", "train", "seed", "test", "row", "metric", "value"])
    for r in results:
        if r["test"] == m.test and "cell" not in r:
            for label, metric in m.rows:
                v = value(r, metric)
                if v is not None:
                    w.writerow([r["algo"], r["train"], r["seed"], r["test"], label, metric, float(v)])
    return buf.getvalue()


def _curve(r: Run, env_steps_per_episode: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(training return [S, U], episodes [U] at the end of each update, [S, U] whether an episode has ended)``."""
    ret = np.asarray(r.metrics["return"], np.float64)  # [S, U]
    episodes = np.arange(1, ret.shape[1] + 1) * r.trainer.steps_per_update / env_steps_per_episode
    ended = np.cumsum(np.asarray(r.metrics["episodes"]), axis=1) > 0  # the metric means something
    return ret, episodes, ended


# ----------------------------------------------------------------------------------------------- cell tables
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def ci95(values: Sequence[float]) -> float:
    """Half-width of the 95% confidence interval of the mean (Student's t, ``n - 1`` degrees of freedom;
    nan for fewer than two values)."""
    v = np.asarray(values, np.float64)
    if len(v) < 2:
        return float("nan")
    return float(_T95.get(len(v) - 1, 1.96) * v.std(ddof=1) / np.sqrt(len(v)))


def fmt(values: Sequence[float] | None) -> str:
    """``"mean ± 95% CI"`` over seeds (every table's cells), two decimals (``—`` for nothing, no ± for one seed)."""
    if values is None or len(values) == 0:
        return "—"
    mean = round(float(np.mean(values)), 2) + 0.0  # + 0.0: no "-0.00"
    return f"{mean:.2f}" if len(values) < 2 else f"{mean:.2f} ± {ci95(values):.2f}"


def cells_csv(exp: Experiment, cells: list[dict]) -> str:
    """``cells.csv``: one row per algorithm, training setting, seed, test and cell (the cell's fields as columns),
    with the mean return and the mean episode sum of every world metric over the cell's episodes."""
    fields = sorted({f for row in cells for f in row["cell"]}, key=lambda f: (f != "n_agents", f))
    metrics = sorted({m for row in cells for m in row.get("metrics", {})})
    buf = io.StringIO()
    w = csv.DictWriter(buf, ["algo", "train", "seed", "test", *fields, "return", *metrics, "episodes"],
                       lineterminator="\r\n")
    w.writeheader()
    for row in cells:
        w.writerow({**{k: row[k] for k in ("algo", "train", "seed", "test", "return", "episodes")}, **row["cell"],
                    **row.get("metrics", {})})
    return buf.getvalue()


def _grid(c: CellTable, cells: list[dict]) -> dict[tuple[str, str], dict[tuple[int, int], list[float]]]:
    """``{(algo, train): {(row value, column value): [value per seed]}}`` of table ``c``'s test and metric
    (rows without that metric are left out)."""
    out: dict[tuple[str, str], dict[tuple[int, int], list[float]]] = {}
    for row in cells:
        value = row["return"] if c.metric == "return" else row.get("metrics", {}).get(c.metric)
        if row["test"] == c.test and value is not None:
            key = (row["cell"][c.rows], row["cell"][c.columns])
            out.setdefault((row["algo"], row["train"]), {}).setdefault(key, []).append(value)
    return out


def _label(exp: Experiment, c: CellTable | TableSpec) -> str:
    """What table ``c``'s numbers are (a cell table's or the main table's)."""
    return c.label or (exp.metric if c.metric == "return" else f"episode sum of {c.metric}")


def _by_column(grid: dict[tuple[int, int], list[float]], columns: Sequence[int]) -> dict[int, list[float]]:
    """Per column value, every seed's mean over the rows: ``{column: [per seed]}``."""
    out = {}
    for col in columns:
        per_row = [np.asarray(v) for (r, c), v in sorted(grid.items()) if c == col]
        if per_row and len({len(v) for v in per_row}) == 1:
            out[col] = list(np.mean(per_row, axis=0))
    return out


def _axes(c: CellTable, grids: dict) -> tuple[list[int], list[int]]:
    keys = {k for g in grids.values() for k in g} | {k for p in c.paper.values() for k in p}
    return sorted({r for r, _ in keys}), sorted({col for _, col in keys})


def cell_markdown(exp: Experiment, cells: list[dict], profile: Profile) -> str:
    """The cell tables for ``table.md``: per trained model its grid (ours beside the paper's where the paper has
    that algorithm), then every model's score per column value averaged over the rows, with its spread."""
    parts: list[str] = []
    for c in exp.cell_tables:
        grids = _grid(c, cells)
        if not grids:
            continue
        rows, cols = _axes(c, grids)
        seeds = sorted({len(v) for g in grids.values() for v in g.values()})
        counts = [x["episodes"] for x in cells if x["test"] == c.test and x["seed"] == 0]
        parts += [f"## {c.title}", "",
                  f"Ours: mean ± 95% confidence interval (Student's t) over {'/'.join(map(str, seeds))} seed(s) "
                  f"of the {_label(exp, c)} under the greedy policy on the test {c.test}'s episodes with that {c.rows} "
                  f"(rows) and {c.columns} (columns), drawn at random: {min(counts)}-{max(counts)} episodes per cell "
                  f"(profile `{profile.name}`). {c.caption}", ""]
        for (algo, train), g in sorted(grids.items(), key=lambda kv: exp.algo_names.index(kv[0][0])):
            paper = c.paper.get(algo, {})
            head = [f"{c.rows} \\ {c.columns}"] + [f"{col}: {w}" for col in cols for w in (("ours", "paper")
                                                                                            if paper else ("ours",))]
            body = []
            for r in rows:
                line = [str(r)]
                for col in cols:
                    line.append(fmt(g.get((r, col))))
                    if paper:
                        line.append(paper_text(paper[(r, col)]) if (r, col) in paper else "—")
                body.append(line)
            parts += [f"### {exp.label(algo)} (trained on {train})", "", markdown(head, body), ""]
        head = ["algorithm", "trained on"] + [f"{c.columns} {col}" for col in cols] + ["spread (max - min)"]
        body = []
        for (algo, train), g in sorted(grids.items(), key=lambda kv: exp.algo_names.index(kv[0][0])):
            by = _by_column(g, cols)
            means = [float(np.mean(by[col])) for col in cols if col in by]
            body.append([exp.label(algo), train] + [fmt(by.get(col)) for col in cols]
                        + [f"{max(means) - min(means):.2f}" if means else "—"])
            if c.paper.get(algo):
                pm = {col: np.mean([v for (r, cc), v in c.paper[algo].items() if cc == col]) for col in cols}
                pv = [float(v) for v in pm.values() if not np.isnan(v)]
                body.append([f"{exp.label(algo)} (paper)", ""] + [f"{pm[col]:.2f}" for col in cols]
                            + [f"{max(pv) - min(pv):.2f}"])
        parts += [f"### By {c.columns} (each seed averaged over the {c.rows} rows first)", "", markdown(head, body), ""]
        parts += [_verdict(exp, c, grids, cols), ""]
        if c.observations:
            parts += [f"The paper's observations: {' '.join(c.observations)}", ""]
    return "\n".join(parts)


def _verdict(exp: Experiment, c: CellTable, grids: dict, cols: Sequence[int]) -> str:
    """Which model varies least across the columns, and which scores best (highest, or lowest for a table whose
    lower numbers are better for the agents) at each column value."""
    means = {k: {col: float(np.mean(v)) for col, v in _by_column(g, cols).items()} for k, g in grids.items()}
    means = {k: m for k, m in means.items() if m}
    name = lambda k: f"{exp.label(k[0])} ({k[1]})"
    spread = {k: max(m.values()) - min(m.values()) for k, m in means.items()}
    least = min(spread, key=spread.get)
    sign = 1.0 if c.higher_is_better else -1.0
    best = [f"{col}: {name(max(means, key=lambda k, col=col: sign * means[k].get(col, -sign * np.inf)))}"
            for col in cols]
    return (f"Least spread across {c.columns}: {name(least)}, {spread[least]:.2f}. "
            f"{'Highest' if c.higher_is_better else 'Lowest'} mean at each {c.columns}: {'; '.join(best)}.")


def model_maps(exp: Experiment, name: str, results: list[dict]) -> dict[tuple[str, str], np.ndarray]:
    """``{(algo, train): [H, W]}``: map ``name`` per test episode (the seeds' sums over the main table's test
    episodes over those episodes, averaged over the seeds), the models in the experiment's order."""
    rows = [r for r in results if r["test"] == exp.table.test and "cell" not in r and name in r.get("maps", {})]
    per: dict[tuple[str, str], list[np.ndarray]] = {}
    for r in rows:
        per.setdefault((r["algo"], r["train"]), []).append(np.asarray(r["maps"][name], np.float64) / r["episodes"])
    cols = exp.table.columns
    order = sorted(per, key=lambda k: (exp.algo_names.index(k[0]), cols.index(k[1]) if k[1] in cols else len(cols)))
    return {k: np.mean(per[k], axis=0) for k in order}


def maps_csv(exp: Experiment, name: str, results: list[dict]) -> str:
    """``maps_<name>.csv``: per algorithm, training setting, seed and cell (row ``y``, column ``x`` of the map), the
    map's value per test episode."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(["algo", "train", "seed", "y", "x", "value"])
    for r in results:
        if r["test"] == exp.table.test and "cell" not in r and name in r.get("maps", {}):
            m = np.asarray(r["maps"][name], np.float64) / r["episodes"]
            for (y, x), v in np.ndenumerate(m):
                w.writerow([r["algo"], r["train"], r["seed"], y, x, f"{v:.6g}"])
    return buf.getvalue()


def write_maps(out: Path, exp: Experiment, results: list[dict], env: Any) -> None:
    """Per declared map (:attr:`Experiment.maps`): ``maps_<name>.png``, one heat map per model on a shared scale
    (darker: more), with the world's ``landmarks()`` (``[(x, y, label)]`` in the map's cells) where it has them, and
    ``maps_<name>.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    marks = env.landmarks() if hasattr(env, "landmarks") else []
    for name, title in exp.maps.items():
        maps = model_maps(exp, name, results)
        if not maps:
            continue
        hi = max(float(m.max()) for m in maps.values()) or 1.0
        fig, axes = plt.subplots(1, len(maps), figsize=(3.4 * len(maps) + 0.8, 3.6), squeeze=False)
        for ax, ((algo, train), m) in zip(axes[0], maps.items(), strict=True):
            im = ax.imshow(m, cmap="Greys", vmin=0, vmax=hi)
            for x, y, label in marks:
                ax.plot(x, y, marker="^", color="tab:red", markersize=6)
                ax.annotate(label, (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6, color="tab:red")
            ax.set_title(f"{exp.label(algo)} ({train})", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="per test episode")
        fig.suptitle(f"{title} ({exp.table.test}, greedy)", fontsize=9)
        fig.savefig(out / f"maps_{name}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        (out / f"maps_{name}.csv").write_text(maps_csv(exp, name, results))


def plot_cells(out: Path, exp: Experiment, cells: list[dict], profile: Profile) -> None:
    """Per cell table: ``heatmap_<name>.png`` (one panel per model, the paper's beside) and ``bars_<name>.png``
    (per column value, every model's score averaged over the rows, with 95% confidence intervals)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for c in exp.cell_tables:
        grids = _grid(c, cells)
        if not grids:
            continue
        rows, cols = _axes(c, grids)
        order = sorted(grids, key=lambda k: exp.algo_names.index(k[0]))
        panels = [(f"{exp.label(a)} ({t})", {k: float(np.mean(v)) for k, v in grids[(a, t)].items()}) for a, t in order]
        panels += [(f"{exp.label(a)} (paper)", dict(p)) for a, p in c.paper.items() if p]
        values = [v for _, g in panels for v in g.values()]
        lo, hi = min(values), max(values)
        fig, axes = plt.subplots(1, len(panels), figsize=(2.2 + 0.55 * len(cols) * len(panels), 0.45 * len(rows) + 1.6),
                                 squeeze=False)
        for ax, (title, g) in zip(axes[0], panels, strict=True):
            m = np.full((len(rows), len(cols)), np.nan)
            for (r, col), v in g.items():
                m[rows.index(r), cols.index(col)] = v
            im = ax.imshow(m, cmap="viridis", vmin=lo, vmax=hi, aspect="auto")
            for i in range(len(rows)):
                for j in range(len(cols)):
                    if not np.isnan(m[i, j]):
                        ax.text(j, i, f"{m[i, j]:.1f}", ha="center", va="center", fontsize=6,
                                color="white" if m[i, j] < (lo + hi) / 2 else "black")
            ax.set_xticks(range(len(cols)), [str(x) for x in cols], fontsize=7)
            ax.set_yticks(range(len(rows)), [str(x) for x in rows], fontsize=7)
            ax.set_xlabel(c.columns, fontsize=8)
            ax.set_title(title, fontsize=8)
        axes[0][0].set_ylabel(c.rows, fontsize=8)
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label=_label(exp, c))
        fig.suptitle(f"{c.title} (profile {profile.name}, mean over seeds)", fontsize=9)
        fig.savefig(out / f"heatmap_{c.name}.png", dpi=110, bbox_inches="tight")
        plt.close(fig)

        fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(cols) + 3), 4.2))
        bars = [(f"{exp.label(a)} ({t})", exp.algo(a).colour, _by_column(grids[(a, t)], cols)) for a, t in order]
        bars += [(f"{exp.label(a)} (paper)", exp.algo(a).colour,
                  {col: [float(np.mean([v for (r, cc), v in p.items() if cc == col]))] for col in cols})
                 for a, p in c.paper.items() if p]
        width = 0.8 / len(bars)
        for k, (label, colour, by) in enumerate(bars):
            xs = [j + (k - (len(bars) - 1) / 2) * width for j, col in enumerate(cols) if col in by]
            ys = [float(np.mean(by[col])) for col in cols if col in by]
            err = [ci95(by[col]) if len(by[col]) > 1 else 0.0 for col in cols if col in by]
            paper = label.endswith("(paper)")
            ax.bar(xs, ys, width, yerr=None if paper else err, capsize=2, label=label, color=colour,
                   alpha=0.45 if paper else 0.9,
                   hatch="//" if paper else None, edgecolor="black", linewidth=0.4)
        ax.set_xticks(range(len(cols)), [str(x) for x in cols])
        ax.set_xlabel(c.columns)
        ax.set_ylabel(f"{_label(exp, c)}\n(mean over {c.rows})")
        ax.set_title(f"{c.title}: by {c.columns} (profile {profile.name}; 95% CI over seeds)", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(out / f"bars_{c.name}.png", dpi=110)
        plt.close(fig)


def curve_rows(r: Run, env_steps_per_episode: int) -> str:
    """``curves.csv``'s rows of one run (no header): every seed's training return per update, once one has ended."""
    ret, episodes, ended = _curve(r, env_steps_per_episode)
    return "".join(f"{r.algo},{r.train},{s},{u + 1},{episodes[u]:.4f},{ret[s, u]:.6g}\n"
                   for s in range(ret.shape[0]) for u in np.flatnonzero(ended[s]))


def _band(ax: Any, exp: Experiment, r: Run, episodes: np.ndarray, values: np.ndarray, ended: np.ndarray) -> None:
    """One run's curve on ``ax``: the mean ± std over seeds of ``values [S, U]`` from the first update where every
    seed has ended an episode, as a moving average over 2% of the run."""
    first = int(np.argmax(ended.all(0))) if ended.all(0).any() else values.shape[1]
    values, episodes = values[:, first:], episodes[first:]
    if values.shape[1] == 0:
        return
    w = max(1, values.shape[1] // 50)
    kernel = np.ones(w) / w
    smooth = np.stack([np.convolve(x, kernel, mode="valid") for x in values])
    x = episodes[w - 1:]
    mean, std = smooth.mean(0), smooth.std(0)
    a = exp.algo(r.algo)
    kw = dict(color=a.colour, linestyle=exp.line_styles.get(r.train, "-"), linewidth=2.2 if a.emphasis else 1.4)
    ax.plot(x, mean, label=f"{a.label} ({r.train})", **kw)
    ax.fill_between(x, mean - std, mean + std, color=a.colour, alpha=0.15, linewidth=0)


def curve_sources(name: str) -> tuple[str, ...]:
    """The keys of a run's metrics that curve ``name`` reads: ``sum/<name>`` for a world metric (or
    ``team_return``), both sums for a ratio ``"<a>/<b>"`` (``order_steps/delivered``: steps per order), the
    trainer's own metric for ``"train/<name>"`` (``train/loss``)."""
    if name.startswith("train/"):
        return (name[len("train/"):],)
    return tuple(f"sum/{part}" for part in name.split("/"))


def per_episode(r: Run, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(values [S, U], ended [S, U])`` of curve ``name`` (:func:`curve_sources`): a world metric's mean over the
    episodes that ended in each update, the last update's carried over where none did (as the return's curve); a
    ratio's quotient of the two sums over those episodes (where the divisor's sum is positive); a trainer metric
    as it is at each update."""
    if name.startswith("train/"):
        values = np.asarray(r.metrics[curve_sources(name)[0]], np.float64)
        return values, np.ones(values.shape, bool)
    sources = curve_sources(name)
    sums = np.asarray(r.metrics[sources[0]], np.float64)
    counts = np.asarray(r.metrics[sources[1] if len(sources) > 1 else "episodes"], np.float64)
    ended = np.cumsum(counts, axis=1) > 0
    last = np.maximum.accumulate(np.where(counts > 0, np.arange(counts.shape[1]), 0), axis=1)  # last update with one
    mean = sums / np.maximum(counts, 1e-12 if len(sources) > 1 else 1)
    values = np.where(ended, np.take_along_axis(mean, last, 1), np.nan)
    return values, ended


def curve_stem(name: str) -> str:
    """The file stem of curve ``name``'s plot: ``curves_<stem>.png`` (``order_steps_per_delivered``)."""
    return name.replace("train/", "train_").replace("/", "_per_")


def write_episode_curves(out: Path, exp: Experiment, runs: list[Run], profile: Profile,
                         env_steps_per_episode: int) -> None:
    """Per declared curve metric (:attr:`Experiment.curve_metrics`): ``curves_<name>.png``, its training curve per
    episode as ``curves.png`` draws the return, and ``episode_curves.csv``: per run, seed and update with an ended
    episode, the episodes that ended and their mean of every curve metric."""
    if not exp.curve_metrics:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in runs if r.status == "done"]
    names = list(exp.curve_metrics)
    rows = [["algo", "train", "seed", "update", "episodes", "ended", *names]]
    # each run's curves of the metrics it has: a trainer metric only some learners report (BC's loss), or a run
    # saved before its metrics were kept, leaves that curve blank for the run (a run with none is left out)
    curves = {r.name: {n: per_episode(r, n) for n in names if all(k in r.metrics for k in curve_sources(n))}
              for r in done}
    curves = {name: c for name, c in curves.items() if c}
    x = {r.name: _curve(r, env_steps_per_episode)[1] for r in done if r.name in curves}  # episodes at each update
    for r in done:
        if r.name not in curves:
            continue
        episodes = x[r.name]
        counts = np.asarray(r.metrics["episodes"])
        for sd in range(counts.shape[0]):
            for u in np.flatnonzero(counts[sd] > 0):
                rows.append([r.algo, r.train, sd, u + 1, f"{episodes[u]:.4f}", int(counts[sd, u]),
                             *(f"{curves[r.name][n][0][sd, u]:.6g}" if n in curves[r.name] else "" for n in names)])
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    (out / "episode_curves.csv").write_text(buf.getvalue())
    for n, label in exp.curve_metrics.items():
        fig, ax = plt.subplots(figsize=(9, 5.5))
        for r in done:
            if n in curves.get(r.name, {}):
                _band(ax, exp, r, x[r.name], *curves[r.name][n])
        _save_curves(fig, ax, out / f"curves_{curve_stem(n)}.png", exp, profile, done, env_steps_per_episode, label,
                     f"{label}, ")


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
        _band(ax, exp, r, episodes, ret, ended)
    _save_curves(fig, ax, out / "curves.png", exp, profile, done, env_steps_per_episode, exp.metric)
    (out / "curves.csv").write_text(buf.getvalue())


def _save_curves(fig: Any, ax: Any, path: Path, exp: Experiment, profile: Profile, done: list[Run], steps: int,
                 ylabel: str, what: str = "") -> None:
    """Label, title and save a figure of training curves (:func:`_band`), then close it."""
    import matplotlib.pyplot as plt

    ax.set_xlabel(f"episodes ({steps} env-steps each)")
    ax.set_ylabel(f"{ylabel} (training, exploring)")
    ax.set_title(f"{exp.title}, profile {profile.name}: {what}mean ± std over {seeds_text(done, exp)} seeds "
                 "(moving average over 2% of a run)", fontsize=9)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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


# curves.csv (every seed's return per update, megabytes at the full budgets) stays with the saved runs
PUBLISHED = ("table.md", "results.csv", "cells.csv", "curves.png", "episode_curves.csv", "config.json",
             "checkpoints.csv", "checkpoints.png")
GIF_LIMIT = 4 << 20  # bytes: a larger GIF stays in the results folder


def publish(exp: Experiment, out: Path, dest: Path, profile: str | None = None) -> list[Path]:
    """Copy an experiment's results (``out``: the folder ``exp run`` wrote) to ``dest``: the tables, CSVs,
    plots, config and GIF, not the saved runs. Refused (``ValueError``) unless ``out`` holds the ``profile``'s
    results (default: the experiment's default, its full profile) with every run of that profile finished."""
    profile = profile or exp.default_profile
    path = out / "config.json"
    if not path.is_file():
        raise ValueError(f"{out} holds no results of experiment {exp.name} (no config.json): run it first")
    config = json.loads(path.read_text())
    got = config.get("profile", {}).get("name")
    if config.get("experiment") != exp.name or got != profile:
        raise ValueError(f"{out} holds experiment {config.get('experiment')!r}, profile {got!r}: only the "
                         f"{profile!r} profile of {exp.name!r} is published")
    done = {(r["algo"], str(r["train"])) for r in config.get("runs", []) if r.get("status") == "done"}
    want = {(a, s) for a, settings in exp.profiles[profile].settings.items() for s in settings}
    if want - done:
        missing = ", ".join(f"{a} on {s}" for a, s in sorted(want - done))
        raise ValueError(f"{out}: not every run of profile {profile!r} has finished ({missing}); run it again")
    dest.mkdir(parents=True, exist_ok=True)
    names = [n for n in PUBLISHED if (out / n).is_file()]
    names += sorted(p.name for pat in ("heatmap_*.png", "bars_*.png", "curves_*.png", "metrics_*.csv")
                    for p in out.glob(pat))
    gif = out / exp.gif
    if gif.is_file() and gif.stat().st_size <= GIF_LIMIT:
        names.append(exp.gif)
    for n in names:
        shutil.copy2(out / n, dest / n)
    return [dest / n for n in names]

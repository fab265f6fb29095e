"""Per-seed metrics files and atomic results files.

Use: ``w = MetricsWriter(dir, num_seeds, steps_per_update); w.append(first_update, {name: [S, K]})``;
``read_metrics(dir, num_seeds)`` reads the history back; ``truncate(dir, n)`` drops rows after the n-th;
``write_json(path, obj)`` writes a whole results file atomically. ``TensorBoardWriter(dir / "tb", dir, S, spu)``
mirrors the rows as TensorBoard event files (its ``callback`` is :func:`jaxmarl_lab.runner.run`'s).

Each seed ``i`` gets ``metrics_seed{i}.csv`` and ``metrics_seed{i}.jsonl`` with one row per update:
``update`` (1-based: the row written after the update-th update), ``env_steps`` (that seed's
env-steps after it) and every metric in sorted order. Floats are written as the shortest decimal
that reads back to the same float32 (non-finite: ``nan``/``inf`` in CSV, ``NaN``/``Infinity`` in
JSONL, as Python's json reads them), so a history read back is bitwise the one written.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MetricsWriter", "read_metrics", "truncate", "write_json", "write_text", "metrics_paths",
           "TensorBoardWriter"]

_FIXED = ("update", "env_steps")


def metrics_paths(directory: str | Path, seed: int) -> tuple[Path, Path]:
    """The ``(csv, jsonl)`` paths of seed ``seed`` in ``directory``."""
    d = Path(directory)
    return d / f"metrics_seed{seed}.csv", d / f"metrics_seed{seed}.jsonl"


def _fmt(x: Any, *, json_style: bool) -> str:
    """The shortest text that reads back to the same value (float32/64, int or bool)."""
    if isinstance(x, bool | np.bool_):
        return str(int(x))
    if isinstance(x, int | np.integer):
        return str(int(x))
    f = float(x)
    if math.isnan(f):
        return "NaN" if json_style else "nan"
    if math.isinf(f):
        return ("Infinity" if f > 0 else "-Infinity") if json_style else ("inf" if f > 0 else "-inf")
    return str(x) if isinstance(x, np.floating) else repr(f)


def write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically (temp file in the same directory, fsync, os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (numpy scalars and arrays become numbers and lists)."""

    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray | np.generic):
            return o.tolist()
        if hasattr(o, "__array__"):
            return np.asarray(o).tolist()
        raise TypeError(f"{type(o).__name__} is not JSON serialisable")

    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")


class MetricsWriter:
    """Appends rows of per-update metrics to each seed's CSV and JSONL files."""

    def __init__(self, directory: str | Path, num_seeds: int, steps_per_update: int) -> None:
        self.directory = Path(directory)
        self.num_seeds = num_seeds
        self.steps_per_update = steps_per_update
        self.directory.mkdir(parents=True, exist_ok=True)

    def append(self, first_update: int, metrics: Mapping[str, np.ndarray]) -> None:
        """Append rows ``first_update, first_update+1, ...`` (1-based) from ``{name: [S, K]}`` arrays."""
        names = sorted(metrics)
        columns = [*_FIXED, *names]
        arrays = {n: np.asarray(metrics[n]) for n in names}
        k = next(iter(arrays.values())).shape[1] if arrays else 0
        for n, a in arrays.items():
            if a.shape != (self.num_seeds, k):
                raise ValueError(f"metric {n!r} has shape {a.shape}, expected {(self.num_seeds, k)}")
        for s in range(self.num_seeds):
            csv_path, jsonl_path = metrics_paths(self.directory, s)
            header = ",".join(columns)
            if csv_path.exists() and csv_path.stat().st_size:
                with open(csv_path) as f:
                    old = f.readline().rstrip("\n")
                if old != header:
                    raise ValueError(f"{csv_path} has columns {old!r}, the run writes {header!r}")
                header = None
            csv_lines, json_lines = [] if header is None else [header], []
            for j in range(k):
                u = first_update + j
                row = [str(u), str(u * self.steps_per_update)]
                row += [_fmt(arrays[n][s, j], json_style=False) for n in names]
                csv_lines.append(",".join(row))
                fields = [f'"update": {u}', f'"env_steps": {u * self.steps_per_update}']
                fields += [f"{json.dumps(n)}: {_fmt(arrays[n][s, j], json_style=True)}" for n in names]
                json_lines.append("{" + ", ".join(fields) + "}")
            for path, lines in ((csv_path, csv_lines), (jsonl_path, json_lines)):
                if not lines:
                    continue
                with open(path, "a") as f:
                    f.write("\n".join(lines) + "\n")

    def sync(self) -> None:
        """Force the files to disk (call before a checkpoint that counts their rows)."""
        for s in range(self.num_seeds):
            for path in metrics_paths(self.directory, s):
                if path.exists():
                    with open(path, "rb+") as f:
                        os.fsync(f.fileno())


def _complete_lines(path: Path) -> list[str]:
    """The newline-terminated lines of ``path`` (a partial last line, from a kill mid-write, is dropped)."""
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")
    return lines[:-1]


def truncate(directory: str | Path, n_rows: int) -> None:
    """Keep only the first ``n_rows`` rows of every ``metrics_seed*`` file in ``directory`` (atomically).

    Raises ValueError when a file holds fewer rows than that (its history cannot be completed).
    """
    d = Path(directory)
    for path in sorted([*d.glob("metrics_seed*.csv"), *d.glob("metrics_seed*.jsonl")]):
        lines = _complete_lines(path)
        header = 1 if path.suffix == ".csv" and lines else 0
        if len(lines) - header < n_rows:
            raise ValueError(f"{path} holds {len(lines) - header} rows, fewer than the {n_rows} to keep")
        keep = lines[: header + n_rows]
        if n_rows == 0 and path.suffix == ".csv":
            keep = []
        if len(keep) != len(lines) or path.read_text() != "".join(line + "\n" for line in lines):
            write_text(path, "".join(line + "\n" for line in keep))


def read_metrics(directory: str | Path, num_seeds: int) -> dict[str, np.ndarray]:
    """The metrics history ``{name: [S, rows]}`` (float32) from the seeds' JSONL files (``update`` excluded)."""
    per_seed = []
    for s in range(num_seeds):
        _, jsonl_path = metrics_paths(directory, s)
        rows = [json.loads(line) for line in _complete_lines(jsonl_path) if line]
        per_seed.append(rows)
    lengths = {len(r) for r in per_seed}
    if len(lengths) > 1:
        raise ValueError(f"metrics files in {directory} hold different numbers of rows: {sorted(lengths)}")
    if not per_seed or not per_seed[0]:
        return {}
    names = [n for n in per_seed[0][0] if n not in _FIXED]
    return {n: np.asarray([[row[n] for row in rows] for rows in per_seed], np.float32) for n in sorted(names)}


class TensorBoardWriter:
    """Every seed's metrics as TensorBoard scalars in ``directory/seed{i}/``, one tag per metric, at the step
    ``env_steps`` of the metrics files (``update * steps_per_update``).

    The first :meth:`append` replaces the event files by the rows that ``metrics_dir``'s metrics files hold
    before it (a resumed run's earlier rows, once each: the files are truncated to the checkpoint), so the
    event files always hold the metrics files' rows; later appends add rows. Needs ``tensorboardX``.
    """

    def __init__(self, directory: str | Path, metrics_dir: str | Path, num_seeds: int, steps_per_update: int) -> None:
        from tensorboardX import FileWriter  # ImportError when it is not installed

        self._file_writer = FileWriter
        self.directory, self.metrics_dir = Path(directory), Path(metrics_dir)
        self.num_seeds, self.steps_per_update = num_seeds, steps_per_update
        self.writers: list[Any] | None = None

    def _open(self, rows: int) -> None:
        """Start new event files holding the first ``rows`` rows of the metrics files."""
        for s in range(self.num_seeds):
            shutil.rmtree(self.directory / f"seed{s}", ignore_errors=True)
        self.writers = [self._file_writer(self.directory / f"seed{s}") for s in range(self.num_seeds)]
        if rows:
            self.append(1, {n: a[:, :rows] for n, a in read_metrics(self.metrics_dir, self.num_seeds).items()})

    def append(self, first_update: int, metrics: Mapping[str, np.ndarray]) -> None:
        """Add updates ``first_update, ...`` (1-based) from ``{name: [S, K]}`` arrays and flush."""
        from tensorboardX.proto.summary_pb2 import Summary

        if self.writers is None:
            self._open(first_update - 1)
        names = sorted(metrics)
        arrays = {n: np.asarray(metrics[n], np.float64) for n in names}
        k = next(iter(arrays.values())).shape[1] if arrays else 0
        for s, w in enumerate(self.writers):
            for j in range(k):
                values = [Summary.Value(tag=n, simple_value=float(arrays[n][s, j])) for n in names]
                w.add_summary(Summary(value=values), (first_update + j) * self.steps_per_update)
            w.flush()

    def callback(self, updates_done: int, metrics: Mapping[str, np.ndarray], state: Any = None) -> None:
        """:func:`jaxmarl_lab.runner.run`'s callback: the chunk that ends after update ``updates_done``."""
        k = next(iter(metrics.values())).shape[1] if metrics else 0
        self.append(updates_done - k + 1, metrics)

    def close(self) -> None:
        """Flush and close the event files."""
        for w in self.writers or []:
            w.close()

"""Pieces every benchmark script shares: atomic JSON results, timing in a child process, and JaxMARL's
baseline scripts run as subprocesses under a watchdog."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def write_json(path: Path, results: dict) -> None:
    """Write ``results`` to ``path`` atomically (a temporary file, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2))
    os.replace(tmp, path)


def keep_skipped(results: dict, path: Path, skipped: dict[str, bool]) -> None:
    """Carry into ``results`` every part skipped this time (``skipped[key]``) from the last results at ``path``,
    with the machine state it was measured in (``kept_from_previous_run``)."""
    previous = json.loads(path.read_text()) if any(skipped.values()) and path.exists() else {}
    for key, skip in skipped.items():
        if skip and key in previous:
            results[key] = previous[key]
            kept = previous.get("kept_from_previous_run", {}).get(key) or {
                "machine": previous.get("machine"), "load_average_end": previous.get("load_average_end")}
            results.setdefault("kept_from_previous_run", {})[key] = kept


# a child that has not finished after this long is killed (JaxMARL's IPPO once hung at 0% CPU); env BENCH_TIMEOUT_S
TIMEOUT_S = float(os.environ.get("BENCH_TIMEOUT_S", 1800))


def run_process(cmd: list[str], what: str, cwd: Path, env: dict[str, str] | None = None,
                timeout_s: float | None = None) -> float:
    """Run ``cmd``; its wall seconds. ``RuntimeError`` naming ``what`` if it fails or outlives ``timeout_s``
    (default :data:`TIMEOUT_S`; the child is killed)."""
    timeout_s = TIMEOUT_S if timeout_s is None else timeout_s
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as err:
        tail = (err.stderr or b"")[-3000:]
        tail = tail.decode(errors="replace") if isinstance(tail, bytes) else tail
        raise RuntimeError(f"{what} did not finish in {timeout_s:.0f} s and was killed (BENCH_TIMEOUT_S raises the "
                           f"limit):\n{tail}") from None
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed:\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def run_child(module: str, name: str, kw: dict[str, Any]) -> dict:
    """``python -m module --child name --child-kw kw`` in a fresh process (its own peak RSS, no compilations
    of the others); the dict it writes to ``--child-out``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, "-m", module, "--child", name, "--child-out", str(out), "--child-kw", json.dumps(kw)]
        run_process(cmd, name, Path(__file__).parent.parent)
        return json.loads(out.read_text())


def run_jaxmarl_script(runner: str, script: str, repo: Path, args: list[str], overrides: list[str],
                       last: float) -> dict:
    """A JaxMARL baseline run by the benchmark's ``runner`` source (``runner.py repo out.json *args
    *overrides``), in a temporary folder: the dict it writes, with the rates every benchmark reports."""
    with tempfile.TemporaryDirectory() as tmp:
        path, out = Path(tmp) / "run_jaxmarl.py", Path(tmp) / "out.json"
        path.write_text(runner)
        wall = run_process([sys.executable, str(path), str(repo), str(out), *args, *overrides],
                           f"JaxMARL's {script}", Path(tmp), {**os.environ, "BENCH_LAST": str(last)})
        res = json.loads(out.read_text())
    steps = res["num_updates"] * res["steps_per_update"] * res["num_seeds"]
    greedy = res.get("final_greedy_return")
    return {**res, "command": f"{script} {' '.join(overrides)}", "process_wall_s": wall, "env_steps": steps,
            "env_steps_per_s": steps / res["run_s"], "env_steps_per_cpu_s": steps / res["cpu_s"],
            "cpu_over_wall": res["cpu_s"] / res["run_s"], "train_return": float(sum(res["final_train_return"]) /
                                                                                 len(res["final_train_return"])),
            "greedy_return": None if greedy is None else float(sum(greedy) / len(greedy))}


def start(title: str, memory_note: str, previous: Path, skipped: dict[str, bool]) -> tuple[Any, dict]:
    """``(console, results)`` of a benchmark run: a header line naming the machine, and the results dict
    with the machine, the memory note and the last results of the parts this run skips."""
    import platform

    import jax
    from rich.console import Console

    con = Console()
    con.print(f"[bold]{title}[/] on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"jax {jax.__version__}, devices {jax.devices()}, load average {os.getloadavg()[0]:.1f}")
    results: dict[str, Any] = {
        "machine": {"processor": platform.processor(), "cores": os.cpu_count(), "jax": jax.__version__,
                    "devices": [str(d) for d in jax.devices()], "load_average_start": os.getloadavg()},
        "memory_note": memory_note,
    }
    # a run of one part keeps the other part's last results (with the machine state they were measured in)
    keep_skipped(results, previous, skipped)
    return con, results


def jaxmarl_version() -> str | None:
    """The installed jaxmarl's version, or None where it is absent."""
    try:
        from importlib.metadata import version

        return version("jaxmarl")
    except Exception:  # noqa: BLE001 - absent or broken install
        return None


def add_part_args(p: Any) -> None:
    """The options every training benchmark has: ``--skip-a``/``--skip-b`` and the hidden child-process ones."""
    import argparse

    p.add_argument("--skip-a", action="store_true", help="part b only")
    p.add_argument("--skip-b", action="store_true", help="part a only")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--child-out", help=argparse.SUPPRESS)
    p.add_argument("--child-kw", default="{}", help=argparse.SUPPRESS)


def serve_child(args: Any, fn: Any) -> dict | None:
    """In a child process (``--child NAME``): ``fn(NAME, **kw)`` written to ``--child-out``; None otherwise."""
    if not args.child:
        return None
    r = fn(args.child, **json.loads(args.child_kw))
    Path(args.child_out).write_text(json.dumps(r))
    return r

"""Pieces every benchmark script shares: atomic JSON results, timing in a child process, JaxMARL's
baseline scripts run as subprocesses under a watchdog, and what the two training benchmarks
(:mod:`benchmarks.bench_train`, :mod:`benchmarks.bench_ppo`) time, run and print alike."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

    from rich.console import Console
    from rich.table import Table

MPE = "MPE_simple_spread_v3"  # part b's environment in both training benchmarks
LAST = 0.05  # the final return averages the episodes of the last 5% of updates
GREEDY_EPISODES = 512  # JaxMARL's TEST_NUM_ENVS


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
    """The options every training benchmark has: ``--jaxmarl-repo``, ``--quick``, ``--seeds``,
    ``--skip-a``/``--skip-b`` and the hidden child-process ones."""
    import argparse

    p.add_argument("--jaxmarl-repo", type=Path, default=None, help="a checkout of github.com/FLAIROx/JaxMARL")
    p.add_argument("--quick", action="store_true", help="fewer timed updates and a short JaxMARL comparison")
    p.add_argument("--seeds", type=int, default=2, help="part b: seeds of each run (JaxMARL vmaps them on one "
                                                         "device; ours runs sharded over the host devices, then on "
                                                         "one device)")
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


def memory_note(one: str, chunk: str) -> str:
    """The results' ``memory_note``: peak RSS of a child running only ``one``, XLA's analysis of ``chunk``."""
    return (f"peak_rss_mb: ru_maxrss of a child process running only that {one} (jax's memory_stats() is None on "
            f"CPU); xla_*_mb: compiled.memory_analysis() of the {chunk}")


def bench_main(args: Any, child: Callable[..., dict], title: str, note: str, path: Path,
               parts: Callable[[Console, dict, Any], None]) -> dict:
    """A training benchmark's run: ``child`` in a child process, else ``parts(con, results, args)``, then written."""
    r = serve_child(args, child)
    if r is not None:
        return r
    skipped = {"pursuit": args.skip_a, "vs_jaxmarl": args.skip_b, **getattr(args, "skip_more", {})}
    con, results = start(title, note, path, skipped)
    parts(con, results, args)
    results["load_average_end"] = os.getloadavg()
    write_json(path, results)
    con.print(f"wrote {path}")
    return results


# ------------------------------------------------------------------------------------------ the training benchmarks


def time_trainer(trainer: Any, seeds: int, chunk: int, repeats: int) -> tuple[dict[str, Any], dict]:
    """``trainer``'s throughput, ``seeds`` seeds on a seed mesh: ``(figures, metrics of the last chunk)``."""
    import resource

    import jax
    import numpy as np

    from jaxmarl_lab.learners.common import run_updates
    from jaxmarl_lab.runner import seed_jit, seed_mesh, shard_seeds
    from jaxmarl_lab.sweep import seed_keys

    mesh = seed_mesh(seeds)
    keys = shard_seeds(seed_keys(seeds), mesh)
    state = jax.block_until_ready(seed_jit(trainer.init, mesh)(keys))

    def run_chunk(s: Any) -> tuple[Any, dict]:
        return run_updates(trainer, s, chunk)

    t0 = time.perf_counter()
    compiled = seed_jit(run_chunk, mesh, donate_argnums=0).lower(state).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    t0 = time.perf_counter()
    state, metrics = jax.block_until_ready(compiled(state))  # untimed (a replay buffer fills past batch_size)
    first_s = time.perf_counter() - t0
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(repeats):
        state, metrics = compiled(state)
    jax.block_until_ready(metrics)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    active = float(np.asarray(state.ts.active).sum(-1).mean())
    updates = repeats * chunk
    env_steps = updates * trainer.steps_per_update * seeds
    figures = {"seeds": seeds, "devices": jax.device_count(), "sharded": mesh is not None,
               "timed_updates_per_seed": updates, "compile_s": compile_s, "first_chunk_s": first_s,
               "seconds": wall, "cpu_over_wall": cpu / wall, "active_agents": active,
               "env_steps_per_s": env_steps / wall, "agent_steps_per_s": env_steps * active / wall,
               "agent_steps_per_cpu_s": env_steps * active / cpu, "updates_per_s": updates / wall,
               "xla_argument_mb": mem.argument_size_in_bytes / 2**20, "xla_temp_mb": mem.temp_size_in_bytes / 2**20,
               "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    return figures, metrics


def run_on_mpe(make_train: Callable[[Any, Any], Any], cfg: Any, seeds: int, repeats: int, what: str,
               devices: int | None = None) -> dict:
    """``make_train(cfg, JaxMARLEnv(MPE))``'s whole run of every seed in one jitted call, the fastest of ``repeats``
    (``devices``: as :func:`run_learner`)."""
    from envs_jax.adapters import JaxMARLEnv

    return run_learner(make_train, cfg, JaxMARLEnv(MPE), seeds, repeats, what, devices)


def run_learner(make_train: Callable[[Any, Any], Any], cfg: Any, env: Any, seeds: int, repeats: int,
                what: str, devices: int | None = None) -> dict:
    """``make_train(cfg, env)``'s whole run of every seed in one jitted call, the fastest of ``repeats``; returns
    as team returns (the per-agent mean times ``n_max``: every slot active, as in MPE and part c's pursuit). The
    seeds are sharded over the first ``devices`` host devices (default: all; 1: vmapped on one device, as
    JaxMARL's scripts run theirs)."""
    import jax
    import numpy as np

    from jaxmarl_lab.runner import seed_jit, seed_mesh, shard_seeds
    from jaxmarl_lab.sweep import seed_keys

    trainer = make_train(cfg, env)
    with warnings.catch_warnings():  # a seed count that does not divide runs unsharded, as JaxMARL's does
        warnings.simplefilter("ignore")
        mesh = seed_mesh(seeds, jax.devices()[:devices] if devices else None)
    keys = shard_seeds(seed_keys(seeds), mesh)
    t0 = time.perf_counter()
    compiled = seed_jit(trainer.train, mesh).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    times = []  # (wall, cpu) of each run, same keys (the same result each time)
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(keys))
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    run_s, cpu_s = min(times)
    if not np.isfinite(np.asarray(metrics["loss"])).all():
        raise FloatingPointError(f"our {what} produced a non-finite loss")
    ret, eps = np.asarray(metrics["return"]), np.asarray(metrics["episodes"])  # [S, U]; per-agent mean return
    last = max(1, int(round(LAST * trainer.num_updates)))
    train_ret = env.n_max * (ret[:, -last:] * eps[:, -last:]).sum(1) / np.maximum(eps[:, -last:].sum(1), 1)
    greedy = jax.jit(jax.vmap(lambda p, k: trainer.greedy_returns(p, k, GREEDY_EPISODES)))(
        state.params, jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))
    greedy = env.n_max * np.asarray(greedy).mean(-1)
    steps = trainer.num_updates * trainer.steps_per_update * seeds
    return {"config": cfg.to_dict(), "seeds": seeds, "sharded": mesh is not None,
            "devices": 1 if mesh is None else mesh.size, "compile_s": compile_s,
            "run_s": run_s, "runs": times, "cpu_s": cpu_s, "cpu_over_wall": cpu_s / run_s,
            "num_updates": trainer.num_updates, "steps_per_update": trainer.steps_per_update, "last_updates": last,
            "env_steps": steps, "env_steps_per_s": steps / run_s, "env_steps_per_cpu_s": steps / cpu_s,
            "final_train_return": train_ret.tolist(), "final_greedy_return": greedy.tolist(),
            "train_return": float(train_ret.mean()), "greedy_return": float(greedy.mean())}


def jaxmarl_missing(con: Console) -> dict | None:
    """Part b's ``{"skipped": why}`` where jaxmarl is not importable (printed); None where it is."""
    try:
        import jaxmarl  # noqa: F401
    except ImportError as e:
        msg = f"part b skipped: jaxmarl is not importable ({e}); install the bench extra: pip install -e \".[bench]\""
        con.print(f"[yellow]{msg}[/]")
        return {"skipped": msg}
    return None


def usable_repo(con: Console, repo: Path | None, script: str, published: str) -> Path | None:
    """``repo``, or None (said why) where none is given or it lacks ``baselines/<script>``."""
    if repo is None:
        con.print("[yellow]part b: no --jaxmarl-repo given (a checkout of FLAIROx/JaxMARL): JaxMARL's script is "
                  f"skipped, ours runs with {published}'s published values[/]")
    elif not (repo / "baselines" / script).exists():
        con.print(f"[yellow]part b: {repo} has no baselines/{script}: JaxMARL's script is skipped[/]")
        return None
    return repo


def part_b_out(repo: Path | None, total: int, seeds: int) -> dict[str, Any]:
    """The keys every part b's results begin with."""
    return {"env": MPE, "total_timesteps": total, "seeds": seeds, "jaxmarl_version": jaxmarl_version(),
            "jaxmarl_repo": None if repo is None else str(repo)}


def summary(r: dict) -> str:
    """The line printed for one side of part b."""
    return (f"    {r['env_steps_per_s']:,.0f} env-steps/s, run {r['run_s']:.1f}s (compile {r['compile_s']:.1f}s), "
            f"return {r['train_return']:.2f}")


def compare(con: Console, out: dict, theirs: tuple[str, Callable[[], dict]] | None,
            ours: tuple[str, Callable[[], dict]], ours_one_device: Callable[[], dict] | None = None) -> None:
    """Part b's ``(label, run)`` sides into ``out``: ``jaxmarl`` (or ``jaxmarl_error``), ``ours``, the ratios; with
    ``ours_one_device`` also our run with every seed on one device as JaxMARL's are (``ours_one_device``) and the
    ratios on the same devices (``same_devices``: the headline, per CPU-second)."""
    if theirs is not None:
        con.print(f"  JaxMARL {theirs[0]} ...")
        try:
            out["jaxmarl"] = r = theirs[1]()
        except RuntimeError as err:  # a hung or failed peer must not cost our side's figures
            out["jaxmarl_error"] = str(err)
            con.print(f"[red]    {str(err).splitlines()[0]}[/]")
        else:
            con.print(summary(r))
    con.print(f"  ours {ours[0]}, same budget ...")
    out["ours"] = r = ours[1]()
    con.print(summary(r))
    if ours_one_device is not None:
        con.print("  ours again, every seed on one device (as JaxMARL's) ...")
        out["ours_one_device"] = one = ours_one_device()
        con.print(summary(one))
    if "jaxmarl" in out:
        out.update(ratios(r, out["jaxmarl"]))
        if ours_one_device is not None:
            out["same_devices"] = same = ratios(one, out["jaxmarl"])
            con.print(f"  [bold]same devices: ours {same['speed_ratio_per_cpu_s']:.2f}x JaxMARL per CPU-second[/] "
                      f"({same['speed_ratio']:.2f}x wall; seeds over {r['devices']} devices: "
                      f"{out['speed_ratio']:.2f}x wall, {out['speed_ratio_per_cpu_s']:.2f}x per CPU-second)")


def ratios(ours: dict, theirs: dict) -> dict[str, float]:
    """Our run's speed over JaxMARL's: env-steps per wall second, per CPU-second, and wall time with compile."""
    return {"speed_ratio": ours["env_steps_per_s"] / theirs["env_steps_per_s"],
            "speed_ratio_per_cpu_s": ours["env_steps_per_cpu_s"] / theirs["env_steps_per_cpu_s"],
            "wall_ratio_incl_compile": (theirs["run_s"] + theirs["compile_s"]) / (ours["run_s"] + ours["compile_s"])}


def time_all(con: Console, names: list[str], known: Any, kind: str, run: Callable[[str], dict], digits: int,
             prefix: str = "", world: str = "pursuit") -> list[dict]:
    """Part a: ``run(name)`` for each name (``SystemExit`` for one not in ``known``) on ``world``, printed as each
    ends."""
    rows = []
    for name in names:
        if name not in known:
            raise SystemExit(f"unknown {kind} {name!r}; known: {', '.join(known)}")
        con.print(f"  {world}, {prefix}{name} ...")
        r = run(name)
        rows.append(r)
        con.print(f"    {r['agent_steps_per_s']:,.0f} agent-steps/s, {r['updates_per_s']:.{digits}f} updates/s, "
                  f"compile {r['compile_s']:.1f}s, peak RSS {r['peak_rss_mb']:,.0f} MB")
    return rows


def pursuit_table(title: str, rows: list[dict], digits: int) -> Table:
    """Part a's table, one row a learner (updates/s with ``digits`` decimals)."""
    from rich.table import Table

    t = Table(title=title)
    for col in ("learner", "agent-steps/s", "per CPU-s", "env-steps/s", "updates/s per seed", "compile s",
                "XLA args+temp MB", "peak RSS MB"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(r["learner"], f"{r['agent_steps_per_s']:,.0f}", f"{r['agent_steps_per_cpu_s']:,.0f}",
                  f"{r['env_steps_per_s']:,.0f}", f"{r['updates_per_s']:.{digits}f}", f"{r['compile_s']:.1f}",
                  f"{r['xla_argument_mb'] + r['xla_temp_mb']:,.0f}", f"{r['peak_rss_mb']:,.0f}")
    return t


def print_vs(con: Console, b: dict, label: str, total: int, seeds: int, config: str, greedy_diff: bool) -> None:
    """Part b's table (ours against JaxMARL on MPE) and the JaxMARL settings not mapped onto ``config``."""
    title = f"{label} on {MPE}, {total:,} env-steps x {seeds} seed(s), same hyperparameters"
    con.print(vs_table(title, b, greedy_diff=greedy_diff))
    con.print(f"not mapped onto {config}: " + "; ".join(b["not_mapped"]))


def vs_table(title: str, b: dict, greedy_diff: bool) -> Table:
    """Part b's table: JaxMARL's side, ours, and (with both) the ratios and return differences."""
    from rich.table import Table

    t = Table(title=title)
    for col in ("", "run s", "compile s", "env-steps/s", "per CPU-s", "final train return", "greedy return"):
        t.add_column(col, justify="right")
    for label, r in (("JaxMARL", b.get("jaxmarl")), ("ours", b["ours"])):
        if r is not None:
            g = "-" if r["greedy_return"] is None else f"{r['greedy_return']:.2f}"
            t.add_row(label, f"{r['run_s']:.1f}", f"{r['compile_s']:.1f}", f"{r['env_steps_per_s']:,.0f}",
                      f"{r['env_steps_per_cpu_s']:,.0f}", f"{r['train_return']:.2f}", g)
    if "speed_ratio" in b:
        ours, theirs = b["ours"], b["jaxmarl"]
        g = f"{ours['greedy_return'] - theirs['greedy_return']:+.2f}" if greedy_diff else ""
        t.add_row("ratio", "", "", f"{b['speed_ratio']:.2f}x (target 2x)", f"{b['speed_ratio_per_cpu_s']:.2f}x",
                  f"{ours['train_return'] - theirs['train_return']:+.2f}", g)
    return t

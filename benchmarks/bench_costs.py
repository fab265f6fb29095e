"""``make bench-costs``: where one training update of each learner spends its time, against this machine's limits.

For IPPO (the MLP, the default CNN and the stride-2 CNN torsos of :mod:`benchmarks.bench_ppo`) and the value
learners DQN and QMIX (the CNN torso of :mod:`benchmarks.bench_train`) on pursuit with 20 wolves, one seed on one
device with both cores (XLA's own threads), the benchmarks' sizes: the wall time of one update, its matrix
FLOPs, the rate they run at as a fraction of this machine's measured fp32 matmul peak, the bytes it moves and
their rate as a fraction of the measured memory bandwidth, and the update's top XLA ops by time (from a
:mod:`jax.profiler` trace).

The matrix FLOPs are counted from the update's jaxpr (:func:`matmul_flops`: every ``dot_general`` and
convolution, a scan's body times its length). XLA's ``cost_analysis()`` counts a loop's body once, so its FLOPs
(elementwise work included) and bytes accessed are taken with every scan counted as often as it runs
(:func:`xla_costs`). The peak is a 2048 x 2048 fp32 matmul timed here, the bandwidth a 256 MB copy-and-add.

Results go to ``benchmarks/results/costs.json`` (written atomically).
"""

from __future__ import annotations

import argparse
import collections
import glob
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.table import Table

import envs_jax
from benchmarks import common
from benchmarks.bench_ppo import TORSOS
from benchmarks.bench_train import LEARNERS
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners import make_train
from jaxmarl_lab.learners.common import run_updates

RESULTS = Path(__file__).parent / "results" / "costs.json"
# the rows: name -> the algorithm and the config fields over the pursuit preset's (the two benchmarks' settings)
ROWS = {**{f"ippo-{name}": {"algo": "ippo", "torso": torso, "rollout_len": 8} for name, torso in TORSOS.items()},
        **{name: {**LEARNERS[name], "torso": "cnn", "rollout_len": 4, "learning_starts": 0}
           for name in ("dqn", "qmix")}}
CONTAINERS = ("ThunkExecutor", "while", "call", "conditional")  # profile events that hold other ops' time


def matmul_flops(jaxpr: Any) -> float:
    """FLOPs of the ``dot_general`` and convolution equations of ``jaxpr`` (a ``Jaxpr`` or ``ClosedJaxpr``), the
    bodies of scans times their lengths, a ``cond``'s costliest branch, a ``while``'s body once."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            free_rhs = [d for i, d in enumerate(rhs) if i not in rc and i not in rb]
            total += 2.0 * math.prod(lhs) * math.prod(free_rhs)
        elif name == "conv_general_dilated":
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            out = eqn.outvars[0].aval.shape
            dn = eqn.params["dimension_numbers"]
            k_spatial = math.prod(rhs[i] for i in dn.rhs_spec[2:])
            total += 2.0 * math.prod(out) * k_spatial * rhs[dn.rhs_spec[1]]
        elif name == "cond":
            total += max(matmul_flops(b) for b in eqn.params["branches"])
        else:
            inner = sum(matmul_flops(v) for v in _sub_jaxprs(eqn))
            total += inner * (eqn.params["length"] if name == "scan" else 1)
    return total


def _sub_jaxprs(eqn: Any) -> list[Any]:
    """The jaxprs an equation holds in its params (a scan's body, a nested jit's, a gradient's ...)."""
    return [v for v in eqn.params.values() if isinstance(v, jax.extend.core.ClosedJaxpr | jax.extend.core.Jaxpr)]


def _xla_cost(closed: Any) -> dict[str, float]:
    """XLA's ``cost_analysis()`` (FLOPs and bytes accessed) of ``closed`` (a ``ClosedJaxpr``) compiled alone."""
    avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in closed.in_avals]
    cost = jax.jit(jax.extend.core.jaxpr_as_fun(closed)).lower(*avals).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return {"flops": float(cost.get("flops", 0.0)), "bytes": float(cost.get("bytes accessed", 0.0))}


def _loops_beyond_once(jaxpr: Any) -> dict[str, float]:
    """What XLA's cost analysis of a program holding ``jaxpr`` leaves out: every scan body's runs after its first
    (compiled alone, times ``length - 1``), and the same for the scans inside it, recursively."""
    extra = {"flops": 0.0, "bytes": 0.0}
    for eqn in getattr(jaxpr, "jaxpr", jaxpr).eqns:
        if eqn.primitive.name == "scan":
            body, length = eqn.params["jaxpr"], eqn.params["length"]
            once = _xla_cost(body) if length > 1 else {"flops": 0.0, "bytes": 0.0}
            inner = _loops_beyond_once(body)
            parts = {k: (length - 1) * once[k] + length * inner[k] for k in extra}
        elif eqn.primitive.name == "cond":
            branches = [_loops_beyond_once(b) for b in eqn.params["branches"]]
            parts = {k: max(b[k] for b in branches) for k in extra}
        else:
            subs = [_loops_beyond_once(v) for v in _sub_jaxprs(eqn)]
            parts = {k: sum(s[k] for s in subs) for k in extra}
        extra = {k: extra[k] + parts[k] for k in extra}
    return extra


def xla_costs(closed: Any) -> dict[str, float]:
    """XLA's FLOPs (every op, elementwise included) and bytes accessed of ``closed`` (a ``ClosedJaxpr``) with every
    scan counted ``length`` times: the whole program's ``cost_analysis()``, which counts a loop's body once, plus
    each scan body compiled alone times its remaining runs. A ``while`` body stays counted once, a ``cond`` adds
    its costliest branch's loops. Compiled alone, a body may fuse a little differently than inside the program."""
    total, extra = _xla_cost(closed), _loops_beyond_once(closed)
    return {k: total[k] + extra[k] for k in total}


def machine_limits(size: int = 2048, mb: int = 256) -> dict[str, float]:
    """This machine's fp32 matmul rate (GFLOP/s, a ``size`` x ``size`` product) and memory bandwidth (GB/s read +
    written by ``x + 1`` over ``mb`` MB, in place), the best of 5 timed runs each."""

    def best(fn: Any, arg: Any) -> float:
        arg = jax.block_until_ready(fn(arg))
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            arg = jax.block_until_ready(fn(arg))
            times.append(time.perf_counter() - t0)
        return min(times)

    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    matmul = best(jax.jit(lambda m: m @ m / size), a)
    x = jnp.zeros(mb * 2**20 // 4, jnp.float32)
    nbytes = x.nbytes
    copy = best(jax.jit(lambda v: v + 1.0, donate_argnums=0), x)  # donated: no fresh pages to fault in
    return {"matmul_gflops": 2 * size**3 / matmul / 1e9, "bandwidth_gbs": 2 * nbytes / copy / 1e9}


def top_ops(compiled: Any, state: Any, n: int | None) -> list[dict[str, Any]]:
    """The ``n`` XLA ops (None: all) of one call of ``compiled(state)`` that took longest (summed over their runs),
    with their share of all ops' time."""
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        jax.block_until_ready(compiled(state))
        jax.profiler.stop_trace()
        data = jax.profiler.ProfileData.from_file(sorted(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True))[-1])
    ops: collections.Counter = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if line.name.startswith("tf_XLA"):
                for ev in line.events:
                    if not ev.name.startswith(CONTAINERS):
                        ops[ev.name] += ev.duration_ns
    total = sum(ops.values()) or 1
    return [{"op": op, "ms": ns / 1e6, "share": ns / total} for op, ns in ops.most_common(n)]


def op_kinds(ops: list[dict[str, Any]]) -> dict[str, float]:
    """Shares of ``ops`` (from :func:`top_ops`) summed by kind: the op name without its ``.N`` suffix
    (``ynn_fusion``: YNNPACK's matmuls with what XLA fused into them, ``dot``: XLA's own matmuls,
    ``concatenate``: the CNN's im2col, ``slice_select_fusion``/``pad_slice_fusion``: its gradient, ...)."""
    kinds: collections.Counter = collections.Counter()
    for o in ops:
        stem, _, n = o["op"].rpartition(".")
        kinds[stem if stem and n.isdigit() else o["op"]] += o["share"]
    return dict(kinds.most_common())


def update_costs(name: str, num_envs: int = 256, repeats: int = 2, n_ops: int = 8) -> dict[str, Any]:
    """Row ``name`` of :data:`ROWS`: one update's time, matrix FLOPs and top ops (one seed, one device)."""
    extra = dict(ROWS[name])
    algo = extra.pop("algo")
    env = envs_jax.make("pursuit", n_wolves=20)
    cfg = learner_config("pursuit", algo, dict(num_envs=num_envs, total_steps=num_envs * extra["rollout_len"] * 8,
                                               **extra))
    trainer = make_train(cfg, env)
    state = jax.block_until_ready(jax.jit(trainer.init)(jax.random.key(0)))

    def one(s: Any) -> Any:
        return run_updates(trainer, s, 1)

    traced = jax.jit(one).trace(state)  # one trace for the FLOP counts and the program
    flops, xla = matmul_flops(traced.jaxpr), xla_costs(traced.jaxpr)
    compiled = traced.lower().compile()
    state, _ = jax.block_until_ready(compiled(state))  # untimed: a replay buffer fills past batch_size
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(state))
        times.append(time.perf_counter() - t0)
    if not np.isfinite(np.asarray(metrics["loss"])).all():
        raise FloatingPointError(f"{name}: non-finite loss in the timed updates")
    seconds = min(times)
    active = float(np.asarray(state.ts.active).sum(-1).mean())  # agents acting per env-step
    ops = top_ops(compiled, state, None)
    return {"learner": name, "config": cfg.to_dict(), "update_s": seconds,
            "agent_steps_per_s": trainer.steps_per_update * active / seconds, "matmul_gflop": flops / 1e9,
            "matmul_gflops": flops / seconds / 1e9, "xla_gflop": xla["flops"] / 1e9, "xla_gbytes": xla["bytes"] / 1e9,
            "gbytes_per_s": xla["bytes"] / seconds / 1e9, "top_ops": ops[:n_ops], "op_kinds": op_kinds(ops)}


def main(argv: list[str] | None = None) -> dict:
    """Measure the machine's limits, then every row of :data:`ROWS` (or ``--learners``); print and write JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--learners", default=",".join(ROWS), help=f"comma-separated rows (default: {','.join(ROWS)})")
    p.add_argument("--num-envs", type=int, default=256, help="parallel envs of the one seed (default 256)")
    args = p.parse_args(argv)
    names = [n for n in args.learners.split(",") if n]
    unknown = sorted(set(names) - set(ROWS))
    if unknown:
        raise SystemExit(f"unknown learners {unknown}; known: {', '.join(ROWS)}")
    con = Console()
    limits = machine_limits()
    con.print(f"this machine: fp32 matmul {limits['matmul_gflops']:.0f} GFLOP/s, memory {limits['bandwidth_gbs']:.1f} "
              f"GB/s ({os.cpu_count()} cores, jax {jax.__version__})")
    rows = []
    for name in names:
        con.print(f"  {name} ...")
        r = update_costs(name, args.num_envs)
        r["fraction_of_peak"] = r["matmul_gflops"] / limits["matmul_gflops"]
        r["fraction_of_bandwidth"] = r["gbytes_per_s"] / limits["bandwidth_gbs"]
        rows.append(r)
    t = Table(title=f"One update on pursuit, 20 wolves, {args.num_envs} envs, one seed on one device")
    for col in ("learner", "update s", "agent-steps/s", "matmul GFLOP", "GFLOP/s", "of peak", "XLA GFLOP", "GB moved",
                "GB/s", "of bandwidth", "op kinds (share)"):
        t.add_column(col, justify="right" if col != "op kinds (share)" else "left")
    for r in rows:
        ops = ", ".join(f"{k} {v:.0%}" for k, v in list(r["op_kinds"].items())[:4])
        t.add_row(r["learner"], f"{r['update_s']:.3f}", f"{r['agent_steps_per_s']:,.0f}", f"{r['matmul_gflop']:.1f}",
                  f"{r['matmul_gflops']:.1f}", f"{r['fraction_of_peak']:.1%}", f"{r['xla_gflop']:.1f}",
                  f"{r['xla_gbytes']:.1f}", f"{r['gbytes_per_s']:.1f}", f"{r['fraction_of_bandwidth']:.1%}", ops)
    con.print(t)
    results = {"machine": {"cores": os.cpu_count(), "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
                           "load_average": os.getloadavg(), **limits},
               "note": "matmul FLOPs counted from the jaxpr (scans times their lengths); xla_gflop (every op) and "
                       "xla_gbytes (bytes accessed) from XLA's cost_analysis() of the update plus every scan body "
                       "compiled alone times its remaining runs (XLA counts a loop's body once); top ops from a "
                       "jax.profiler trace of one update (share of all XLA ops' time), op_kinds the same summed by op "
                       "name without its .N suffix", "rows": rows}
    common.write_json(RESULTS, results)
    return results


if __name__ == "__main__":
    main()

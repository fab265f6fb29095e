"""Command line: train, evaluate and render.

    python -m jaxmarl_lab train --env pursuit --algo qmix --seeds 4 --set lr=5e-4
    python -m jaxmarl_lab eval --checkpoint runs/pursuit_qmix --episodes 64 --gif wolves.gif
    python -m jaxmarl_lab eval --checkpoint runs/swarm_poca --demos expert.npz   # demonstrations for BC
    python -m jaxmarl_lab demos --env swarm --scripted charge --out charge.npz    # a scripted policy's, for BC
    python -m jaxmarl_lab results [PATH ...] [--json]

``train`` shows a progress bar, writes per-seed metrics (CSV and JSONL, and TensorBoard event
files under ``tb/seed<i>/`` unless ``--no-tensorboard``), orbax checkpoints and ``results.json``
under ``--out`` (default ``runs/<env>_<algo>``);
``--resume`` continues a killed run from its last checkpoint with the same result.
``eval`` restores the last checkpoint of a run and reports the greedy per-agent return
of every seed, optionally on other world settings (``--env-set n_wolves=(8,20)``), and
can render a GIF of seed 0's greedy policy (recurrent agents carry their state through it) and record its play
as demonstrations for behaviour cloning (``--demos``, :mod:`jaxmarl_lab.demos`).
``results`` lists train runs and experiment results with their summaries (:mod:`jaxmarl_lab.results`).
Every learner is driven through the learner protocol (:mod:`jaxmarl_lab.learners.protocol`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.table import Table

import envs_jax
from jaxmarl_lab import checkpoint, results
from jaxmarl_lab.config import learner_config, parse_overrides
from jaxmarl_lab.learners import algorithms, make_train
from jaxmarl_lab.learners.protocol import Trainer
from jaxmarl_lab.logging import TensorBoardWriter, write_json
from jaxmarl_lab.runner import run
from jaxmarl_lab.sweep import seed_keys


def _build(env_name: str, algo: str, learner: dict, world: dict):
    env = envs_jax.make(env_name, **world)
    return env, make_train(learner_config(env_name, algo, learner), env)


def _evaluate(trainer, state, episodes: int, env, seeds: int, key: int = 12345) -> np.ndarray:
    """Greedy mean per-agent return of every seed's parameters, ``[S]``."""
    fn = jax.jit(jax.vmap(lambda p, k: trainer.greedy_returns(p, k, episodes, env).mean()))
    return np.asarray(fn(state.params, jax.vmap(jax.random.key)(np.arange(seeds) + key)))


def greedy_policy(trainer: Trainer, params: Any, n_slots: int) -> tuple[Callable, Any]:
    """The trainer's greedy policy on one (unbatched) episode of a world with ``n_slots`` slots, as a
    stateful policy of :func:`envs_jax.render.rollout`: ``(policy(key, ts, carry) -> (actions, carry),
    initial carry)``; the carry holds the learner's acting state and whether the next step is the first."""

    def policy(key, ts, carry):
        inner, first = carry
        actions, inner = trainer.act(params, jax.tree.map(lambda x: x[None], ts), key, inner, first, greedy=True)
        return jax.tree.map(lambda x: x[0], actions), (inner, jnp.zeros_like(first))

    return policy, (trainer.initial_carry((1, n_slots)), jnp.ones(1, bool))


def _table(title: str, returns: np.ndarray) -> Table:
    t = Table(title=title)
    t.add_column("seed", justify="right")
    t.add_column("greedy mean return per agent", justify="right")
    for i, r in enumerate(returns):
        t.add_row(str(i), f"{r:.3f}")
    t.add_row("mean +- std", f"{returns.mean():.3f} +- {returns.std():.3f}")
    return t


def _non_negative(text: str) -> int:
    """An integer >= 0 for argparse."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


class UsageError(Exception):
    """A command line that cannot be carried out: ``main`` prints it as one line and exits with 2."""


def _check_out(out: Path, resume: bool) -> None:
    """Refuse (before building anything) an ``--out`` that already holds a run, unless ``--resume``."""
    if resume:
        return
    step = checkpoint.latest_step(out / "checkpoints")
    files = sorted(out.glob("metrics_seed*"))
    if step is not None or files:
        held = f"checkpoint step {step}" if step is not None else files[0].name
        raise UsageError(f"{out} already holds a run ({held}): pass --resume to continue it, "
                         "or choose another --out directory")


def _tensorboard(out: Path, seeds: int, steps_per_update: int, con: Console) -> TensorBoardWriter | None:
    """The run's TensorBoard writer (``out/tb/seed<i>/``), or None (with a note) without tensorboardX."""
    try:
        return TensorBoardWriter(out / "tb", out, seeds, steps_per_update)
    except ImportError:
        con.print("[yellow]tensorboardX is not installed: no TensorBoard event files (pip install tensorboardX)[/]")
        return None


def train(args: argparse.Namespace) -> dict:
    con = Console()
    out = Path(args.out or f"runs/{args.env}_{args.algo}")
    _check_out(out, args.resume)
    learner, world = parse_overrides(args.set), parse_overrides(args.env_set)
    env, trainer = _build(args.env, args.algo, learner, world)
    cfg = trainer.config
    meta = {"env": args.env, "algo": args.algo, "env_overrides": world, "learner": cfg.to_dict(),
            "seeds": args.seeds, "base_seed": args.seed}
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(meta, indent=2))  # from the start: eval reads a run in progress too
    chunk = args.chunk or max(1, trainer.num_updates // 20)
    con.print(f"[bold]{args.algo}[/] on [bold]{args.env}[/] {env!r}: {trainer.num_updates} updates of "
              f"{trainer.steps_per_update} env-steps, {args.seeds} seed(s), chunks of {chunk} -> {out}")
    tb = None if args.no_tensorboard else _tensorboard(out, args.seeds, trainer.steps_per_update, con)
    try:
        state, metrics = run(trainer, seed_keys(args.seeds, args.seed), chunk=chunk, out_dir=out,
                             checkpoint_every=args.checkpoint_every, resume=args.resume,
                             progress=not args.no_progress, config=meta, callback=None if tb is None else tb.callback)
    finally:
        if tb is not None:
            tb.close()
    greedy: dict = {"greedy_return": None, "greedy_return_mean": None}  # --eval-episodes 0: no evaluation
    if args.eval_episodes:
        returns = _evaluate(trainer, state, args.eval_episodes, env, args.seeds)
        con.print(_table(f"{args.algo} on {args.env}: greedy evaluation ({args.eval_episodes} episodes per seed)",
                         returns))
        greedy = {"greedy_return": returns.tolist(), "greedy_return_mean": float(returns.mean())}
    results = {**meta, **greedy, "final_train_return": np.asarray(metrics["return"])[:, -1].tolist()}
    write_json(out / "results.json", results)
    return results


def evaluate(args: argparse.Namespace) -> dict:
    con = Console()
    run_dir = Path(args.checkpoint)
    meta_path = run_dir / "run.json"
    if not meta_path.exists():
        raise SystemExit(f"{run_dir} is not a training run directory (no run.json)")
    meta = json.loads(meta_path.read_text())
    learner = {k: v for k, v in meta["learner"].items() if k != "algo"}
    env_train, trainer = _build(meta["env"], meta["algo"], learner, meta["env_overrides"])
    keys = seed_keys(meta["seeds"], meta["base_seed"])
    like = jax.eval_shape(jax.vmap(trainer.init), keys)
    state, info = checkpoint.restore(run_dir / "checkpoints", like=like)
    env = envs_jax.make(meta["env"], **{**meta["env_overrides"], **parse_overrides(args.env_set)})
    returns = _evaluate(trainer, state, args.episodes, env, meta["seeds"])
    con.print(_table(f"{meta['algo']} on {meta['env']} {parse_overrides(args.env_set) or ''}", returns))
    out = {"run": str(run_dir), "env_overrides": parse_overrides(args.env_set), "greedy_return": returns.tolist(),
           "greedy_return_mean": float(returns.mean()), "checkpoint_meta": info}
    if args.gif:
        from envs_jax.render import frame, rollout, save_gif

        params = jax.tree.map(lambda x: x[0], state.params)
        policy, carry = greedy_policy(trainer, params, env.n_max)
        states = rollout(env, jax.random.key(args.seed), args.steps, policy=policy, carry=carry, stateful=True)
        n = save_gif([frame(env, s, cell=args.cell) for s in states], args.gif)
        con.print(f"wrote {args.gif}: {n} frames")
        out["gif"] = args.gif
    if args.demos:
        from jaxmarl_lab import demos

        params = jax.tree.map(lambda x: x[0], state.params)
        rec = demos.record(trainer, params, jax.random.key(args.seed), args.demo_steps, args.demos, env=env,
                           greedy=not args.sample)
        how = "sampled" if args.sample else "greedy"
        con.print(f"wrote {args.demos}: {len(rec['active'])} steps of seed 0's {how} play, {rec['episodes']} "
                  f"episodes ended, mean return per agent {rec['returns']:.3f}")
        out["demos"] = {"path": args.demos, "steps": len(rec["active"]), "episodes": rec["episodes"],
                        "returns": rec["returns"]}
    return out


def record_demos(args: argparse.Namespace) -> dict:
    """``demos``: the world's scripted policy ``--scripted`` playing the learning team, recorded to ``--out``."""
    from jaxmarl_lab import demos

    env = envs_jax.make(args.env, **parse_overrides(args.env_set))
    rec = demos.record_scripted(env, args.scripted, jax.random.key(args.seed), args.steps, args.out, args.envs)
    metrics = ", ".join(f"{k} {v:.3f}" for k, v in rec["metrics"].items())
    Console().print(f"wrote {args.out}: {len(rec['active'])} steps of {args.scripted!r} on {args.env}, "
                    f"{rec['episodes']} episodes ended (per episode: return per agent {rec['returns']:.3f}, {metrics})")
    return {"path": args.out, "steps": len(rec["active"]), "episodes": rec["episodes"], "returns": rec["returns"],
            "metrics": rec["metrics"]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m jaxmarl_lab", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train seeds of a learner on a world")
    t.add_argument("--env", required=True, choices=envs_jax.list_envs())
    t.add_argument("--algo", required=True, choices=algorithms())
    t.add_argument("--seeds", type=int, default=1)
    t.add_argument("--seed", type=int, default=0, help="first seed")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="learner option (repeatable)")
    t.add_argument("--env-set", action="append", metavar="KEY=VALUE", help="world option (repeatable)")
    t.add_argument("--out", help="run directory (default runs/<env>_<algo>)")
    t.add_argument("--chunk", type=int, default=0, help="updates per jitted chunk (default: 1/20 of the run)")
    t.add_argument("--checkpoint-every", type=int, default=5, help="chunks between checkpoints")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard event files (<out>/tb/)")
    t.add_argument("--eval-episodes", type=_non_negative, default=32,
                   help="greedy episodes per seed after training (0: none)")
    e = sub.add_parser("eval", help="evaluate the last checkpoint of a run")
    e.add_argument("--checkpoint", required=True, help="run directory written by train")
    e.add_argument("--episodes", type=int, default=32)
    e.add_argument("--env-set", action="append", metavar="KEY=VALUE", help="world option for evaluation")
    e.add_argument("--gif", help="also render seed 0's greedy policy to this GIF")
    e.add_argument("--steps", type=int, default=100, help="GIF length")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--cell", type=int, default=4)
    e.add_argument("--demos", help="also record seed 0's play as demonstrations to this .npz (jaxmarl_lab.demos)")
    e.add_argument("--demo-steps", type=int, default=20_000, help="env-steps of play to record")
    e.add_argument("--sample", action="store_true", help="record sampled actions instead of greedy ones")
    d = sub.add_parser("demos", help="record a two-team world's scripted policy as demonstrations (BC)")
    d.add_argument("--env", required=True, choices=envs_jax.list_envs())
    d.add_argument("--scripted", required=True, help="the world's scripted policy for the learning team (charge)")
    d.add_argument("--env-set", action="append", metavar="KEY=VALUE", help="world option (repeatable)")
    d.add_argument("--steps", type=int, default=20_000, help="env-steps to record")
    d.add_argument("--envs", type=int, default=16, help="parallel envs")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", required=True, help="the .npz to write (jaxmarl_lab.demos)")
    results.add_arguments(sub.add_parser("results", help="list train runs and experiments with their summaries"))
    args = p.parse_args(argv)
    try:
        if args.command == "results":
            return results.run(args)
        if args.command == "demos":
            return record_demos(args)
        return train(args) if args.command == "train" else evaluate(args)
    except (UsageError, results.NotFound) as err:
        print(f"{p.prog} {args.command}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    sys.exit(0 if main() else 1)

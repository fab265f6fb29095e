"""Models through training: every run's snapshots (:attr:`~jaxmarl_lab.experiment.spec.Profile.checkpoints`)
against the experiment's reference test and, head to head, against another training setting's
(:class:`~jaxmarl_lab.experiment.spec.Checkpoints`).

A row of ``checkpoints.csv`` is one seed's snapshot in one match: ``algo, train, seed, checkpoint, env_steps,
opponent`` (the reference test's name, or ``"<setting> (head to head)"``), ``side`` (which of the ``sides``
overrides; ``-1`` for the reference), ``episodes``, ``value`` (the learning team's mean per episode of the
table's metric, or its mean per-agent return) and a column per metric of ``Checkpoints.metrics``.
``checkpoints.png`` draws the seeds' mean and 95% interval of ``value`` against env-steps, a panel per opponent;
``table.md`` gets every column's as a table.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console

from envs_jax.teams import PolicyOpponent
from jaxmarl_lab.experiment.outputs import ci95, fmt, markdown
from jaxmarl_lab.experiment.programs import abstract_params, compile_now, evaluate, mesh_for, snapshot_updates
from jaxmarl_lab.experiment.spec import Experiment, Profile
from jaxmarl_lab.experiment.store import Run, load_snapshots
from jaxmarl_lab.learners.evaluate import trainer_episodes
from jaxmarl_lab.runner import seed_jit, shard_seeds

__all__ = ["checkpoint_markdown", "checkpoints_csv", "evaluate_checkpoints", "match_program", "play_matches",
           "plot_checkpoints"]

HEAD = ("algo", "train", "seed", "checkpoint", "env_steps", "opponent", "side", "episodes", "value")


def match_program(trainer: Any, rival: Any, env: Any, episodes: int, models: int) -> tuple[Any, tuple]:
    """``(jitted fn, abstract args)``: ``fn(params, rival_params, keys)`` plays ``episodes`` greedy episodes of
    each of ``models`` pairs: ``trainer``'s policy on the learning team of ``env``, ``rival``'s greedy policy
    (:meth:`~jaxmarl_lab.learners.ppo.PPOTrainer.opponent_policy`) on the other; per-episode returns and world
    metrics ``[models, episodes]`` (:func:`~jaxmarl_lab.learners.evaluate.trainer_episodes`)."""

    def program(params, other, key):
        arena = env.against(PolicyOpponent(rival.opponent_policy(greedy=True), other))
        return trainer_episodes(trainer, params, key, episodes, arena)

    def stacked(t):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((models, *x.shape), x.dtype), abstract_params(t))

    keys = jax.eval_shape(lambda: jax.vmap(jax.random.key)(jnp.zeros(models, jnp.int32)))
    return seed_jit(program, mesh_for(models)), (stacked(trainer), stacked(rival), keys)


def play_matches(trainer: Any, rival: Any, env: Any, params: Any, rival_params: Any, episodes: int, seed: int,
                 fast_compile: bool = False) -> dict[str, np.ndarray]:
    """Compile and run :func:`match_program` on stacked host parameters (every pair plays the same episodes)."""
    m = int(jax.tree.leaves(params)[0].shape[0])
    compiled, _ = compile_now(*match_program(trainer, rival, env, episodes, m), fast_compile)
    mesh = mesh_for(m)
    keys = jax.vmap(jax.random.key)(jnp.full(m, seed))
    out = compiled(shard_seeds(params, mesh), shard_seeds(rival_params, mesh), shard_seeds(keys, mesh))
    return jax.tree.map(np.asarray, jax.block_until_ready(out))


def _fields(exp: Experiment) -> dict[str, str]:
    """A row's value columns and the evaluation output each reads: ``value``, the table's metric (or the return),
    and every metric of the experiment's :attr:`Checkpoints.metrics`."""
    return {"value": exp.table.metric, **{m: m for m in exp.checkpoints.metrics}}


def _values(exp: Experiment, out: dict) -> dict[str, np.ndarray]:
    """Per model, the means over its episodes of every column of :func:`_fields`."""
    return {k: np.asarray(out[m]).mean(-1) for k, m in _fields(exp).items()}


def _flat(tree: Any, seeds: int) -> Any:
    """The first ``seeds`` of ``[S, C, ...]`` as ``[seeds * C, ...]``."""
    return jax.tree.map(lambda x: np.asarray(x)[:seeds].reshape(-1, *np.shape(x)[2:]), tree)


def _rows(r: Run, values: dict[str, np.ndarray], seeds: int, opponent: str, side: int, episodes: int) -> list[dict]:
    at = snapshot_updates(r.trainer, int(values["value"].size // seeds))
    spu = int(r.trainer.steps_per_update)
    grids = {k: v.reshape(seeds, len(at)) for k, v in values.items()}
    return [{"algo": r.algo, "train": r.train, "seed": s, "checkpoint": c, "env_steps": u * spu,
             "opponent": opponent, "side": side, "episodes": episodes, **{k: float(g[s, c]) for k, g in grids.items()}}
            for s in range(seeds) for c, u in enumerate(at)]


def evaluate_checkpoints(exp: Experiment, runs: list[Run], profile: Profile, store: Path, world_of: Any,
                         console: Console) -> list[dict]:
    """Every finished run's snapshots on the reference test, then the head-to-head matches: the rows of
    ``checkpoints.csv``. ``world_of(run, test, overrides)`` builds a test's world for a run."""
    spec = exp.checkpoints
    if spec is None or not profile.checkpoints:
        return []
    done = {r.train: r for r in runs if r.status == "done"}
    snaps: dict[str, Any] = {}
    for name, r in done.items():
        try:
            snaps[name] = r.snapshots if r.snapshots is not None else load_snapshots(r, store / r.name,
                                                                                     profile.checkpoints)
        except (OSError, ValueError) as err:
            console.print(f"[yellow]{r.label}: no snapshots to evaluate ({type(err).__name__}: {err})[/]")
    rows: list[dict] = []
    seed, episodes = exp.test(spec.test).seed, min(spec.episodes, profile.eval_episodes)
    for name, tree in snaps.items():
        r = done[name]
        flat = _flat(tree, r.seeds)
        with console.status(f"evaluating {r.label}'s snapshots on test {spec.test} ..."):
            out, _ = evaluate(r.trainer, flat, world_of(r, spec.test, {}), episodes, seed, profile.fast_compile,
                              per_episode=True)
        rows += _rows(r, _values(exp, out), r.seeds, spec.test, -1, episodes)
    for pair in (p for p in spec.head_to_head if all(t in snaps for t in p)):
        a, b = (done[t] for t in pair)
        seeds = min(a.seeds, b.seeds)
        pa, pb = (_flat(snaps[t], seeds) for t in pair)
        for side, overrides in enumerate(spec.sides):
            with console.status(f"{a.label} against {b.label} through training, side {side} ..."):
                out = play_matches(a.trainer, b.trainer, world_of(a, spec.test, dict(overrides)), pa, pb,
                                   episodes, seed + 1 + side, profile.fast_compile)
            rows += _rows(a, _values(exp, out), seeds, f"{b.train} (head to head)", side, episodes)
    return rows


def checkpoints_csv(rows: list[dict]) -> str:
    """``checkpoints.csv``: one row per seed, snapshot and match (module docstring), then a column per metric of
    :attr:`Checkpoints.metrics`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[*HEAD, *(k for k in rows[0] if k not in HEAD)], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _series(rows: list[dict], field: str = "value") -> dict[tuple[str, str, str], dict[int, list[float]]]:
    """``(opponent, algo, train) -> env_steps -> the seeds' values of field`` (a head-to-head's sides averaged per
    seed)."""
    per: dict[tuple, dict[int, dict[int, list[float]]]] = {}
    for x in rows:
        per.setdefault((x["opponent"], x["algo"], x["train"]), {}).setdefault(x["env_steps"], {}).setdefault(
            x["seed"], []).append(x[field])
    return {k: {steps: [float(np.mean(v)) for _, v in sorted(seeds.items())] for steps, seeds in sorted(d.items())}
            for k, d in per.items()}


def _label(exp: Experiment) -> str:
    return exp.table.label or exp.table.metric


def checkpoint_markdown(exp: Experiment, rows: list[dict], profile: Profile) -> str:
    """``table.md``'s section: per opponent, a row per snapshot, a column per run (mean ± 95% CI over seeds)."""
    if not rows:
        return ""
    series = _series(rows)
    spec = exp.checkpoints
    out = [f"\n## Through training: {_label(exp)} of greedy snapshots\n",
           f"{profile.checkpoints} snapshots per seed, evenly through training; each plays {int(rows[0]['episodes'])} "
           f"episodes against each opponent (head to head: the first setting's snapshot against the second's of "
           f"the same seed and checkpoint, greedy both, {len(spec.sides)} side(s) averaged).\n"]
    fields = _fields(exp)
    columns = {f: _series(rows, f) for f in fields}
    for opponent in dict.fromkeys(k[0] for k in series):
        keys = [k for k in series if k[0] == opponent]
        steps = sorted({s for k in keys for s in series[k]})
        head = ["env-steps", *(f"{exp.label(a)} ({t}): {m}" for _, a, t in keys for m in fields.values())]
        body = [[f"{s:,}", *(fmt(columns[f][k].get(s)) for k in keys for f in fields)] for s in steps]
        out.append(f"\nAgainst {opponent}:\n\n" + markdown(head, body))
    return "\n".join(out)


def plot_checkpoints(out: Path, exp: Experiment, rows: list[dict], profile: Profile) -> None:
    """``checkpoints.png``: a panel per opponent, the seeds' mean and 95% interval against env-steps."""
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = _series(rows)
    opponents = list(dict.fromkeys(k[0] for k in series))
    fig, axes = plt.subplots(1, len(opponents), figsize=(6 * len(opponents), 4.5), squeeze=False)
    for ax, opponent in zip(axes[0], opponents, strict=True):
        for (o, algo, train), d in series.items():
            if o != opponent:
                continue
            a = exp.algo(algo)
            x = np.asarray(list(d))
            mean = np.asarray([np.mean(v) for v in d.values()])
            half = np.nan_to_num(np.asarray([ci95(v) for v in d.values()]))
            kw = dict(color=a.colour, linestyle=exp.line_styles.get(train, "-"), linewidth=2.2 if a.emphasis else 1.4)
            ax.plot(x, mean, marker="o", markersize=3, label=f"{a.label} ({train})", **kw)
            ax.fill_between(x, mean - half, mean + half, color=a.colour, alpha=0.15, linewidth=0)
        ax.set_title(f"against {opponent}", fontsize=10)
        ax.set_xlabel("env-steps")
        ax.set_ylabel(f"{_label(exp)} (greedy)")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(f"{exp.title}, profile {profile.name}: snapshots through training (mean ± 95% CI over seeds)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "checkpoints.png", dpi=110)
    plt.close(fig)

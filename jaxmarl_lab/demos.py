"""Demonstrations for behaviour cloning: a policy's play recorded to a file and loaded back for a world.

    demos = record(trainer, params, key, steps=20_000, path="expert.npz")  # a trained model's greedy play
    demos = record_scripted(env, "charge", key, steps=20_000, path="charge.npz")  # a world's scripted policy
    config = POCAConfig(bc_demos="expert.npz", bc_strength=0.5)            # then trained with BC mixed in

The file is numpy's ``.npz``; every array's first axis is the recorded time step of one env (``N`` rows, rows in
which no agent acted left out):

* ``obs [N, n, *obs_shape]`` (the world's observation dtype), ``active [N, n]`` and ``mask [N, n, A]`` (bool):
  what the policy saw;
* the actions it took, as the world got them (Box leaves clipped to their bounds): ``action [N, n, ...]`` for a
  world with one action leaf, ``action.<key>`` per leaf of a mixed action spec (``action.drive``,
  ``action.fire``);
* 0-d metadata: ``world`` (its name), ``spec`` (the action spec's ``repr``), ``episodes`` (episodes that ended
  during the recording), ``returns`` (their mean per-agent return) and ``metric.<name>`` (their mean of every
  scalar metric of the world's ``info``, e.g. ``metric.win``).

:func:`load` refuses (``ValueError``) a file whose observations, slots or action spec are not the world's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.core import Env, action_shapes
from envs_jax.wrappers import AutoReset, EpisodeStats
from jaxmarl_lab.learners.common import STANDARD
from jaxmarl_lab.learners.evaluate import state_field

__all__ = ["load", "record", "record_scripted", "save"]

ROOT = Path(__file__).resolve().parents[1]  # the project's folder: relative paths are tried there after the cwd


def record(trainer: Any, params: Any, key: jax.Array, steps: int, path: str | Path | None = None,
           env: Env | None = None, greedy: bool = True, num_envs: int = 16) -> dict:
    """``steps`` env-steps (rounded up to whole steps of ``num_envs`` envs) of ``trainer``'s policy with
    ``params`` on ``env`` (default: the trainer's world), greedy or sampled; saved to ``path`` when given.
    Returns the demonstrations as :func:`load` does (plus ``episodes``, ``returns`` and ``metrics``: the ended
    episodes' count, mean return per agent and means of the world's metrics)."""
    env = trainer.base if env is None else env

    def act(k, state, ts, carry, first):
        return trainer.act(params, ts, k, carry, first, greedy=greedy)

    return _record(env, act, trainer.initial_carry((num_envs, env.n_max)), key, steps, path, num_envs)


def record_scripted(env: Env, name: str, key: jax.Array, steps: int, path: str | Path | None = None,
                    num_envs: int = 16) -> dict:
    """As :func:`record`, the demonstrator the two-team world's scripted policy ``name`` driving the learning team
    (:meth:`~envs_jax.teams.TwoTeamEnv.scripted_policy`; e.g. the swarm's ``"charge"``)."""
    if not hasattr(env, "scripted_policy"):
        raise ValueError(f"{env.name} has no scripted policies to record (not a two-team world)")
    policy = jax.vmap(env.scripted_policy(name))

    def act(k, state, ts, carry, first):
        return policy(jax.random.split(k, num_envs), state_field(state, "world")), carry

    return _record(env, act, None, key, steps, path, num_envs)


def _record(env: Env, act: Any, carry: Any, key: jax.Array, steps: int, path: str | Path | None,
            num_envs: int) -> dict:
    """``act(key, state, ts, carry, first) -> (actions, carry)`` played on ``num_envs`` auto-resetting copies of
    ``env`` for ``steps`` env-steps (rounded up), recorded (and saved to ``path``)."""
    if steps < 1 or num_envs < 1:
        raise ValueError(f"steps and num_envs must be positive, got steps={steps}, num_envs={num_envs}")
    world = EpisodeStats(AutoReset(env))
    length = -(-steps // num_envs)

    @jax.jit
    def play(key):
        k_reset, k_run = jax.random.split(key)
        state, ts = jax.vmap(world.reset)(jax.random.split(k_reset, num_envs))

        def step(c, k):
            state, ts, carry, first = c
            k_act, k_env = jax.random.split(k)
            action, carry = act(k_act, state, ts, carry, first)
            state, nxt = jax.vmap(world.step)(jax.random.split(k_env, num_envs), state, action)
            ep = nxt.info["episode"]
            row = dict(obs=ts.obs, active=ts.active, mask=ts.action_mask, action=action)
            return (state, nxt, carry, nxt.done), (row, ep)

        _, (rows, ep) = jax.lax.scan(step, (state, ts, carry, jnp.ones(num_envs, bool)),
                                     jax.random.split(k_run, length))
        return rows, ep

    rows, ep = jax.device_get(play(key))
    rows = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), rows)  # [T * E, ...]
    keep = rows["active"].any(-1)
    demos = jax.tree.map(lambda x: x[keep], rows)
    done = ep["done"]
    n_done = int(done.sum())

    def mean(x):
        return float((x * done).sum() / max(n_done, 1))

    demos["episodes"] = n_done
    demos["returns"] = mean(ep["mean_return"])
    demos["metrics"] = {k: mean(v) for k, v in ep.items() if k not in STANDARD}
    if path is not None:
        save(path, demos, env)
    return demos


def save(path: str | Path, demos: dict, env: Env) -> None:
    """Write ``demos`` (``obs``, ``active``, ``mask``, the ``action`` tree, optionally ``episodes`` and
    ``returns``) for ``env`` in the module's format."""
    arrays = {k: np.asarray(demos[k]) for k in ("obs", "active", "mask")}
    action = demos["action"]
    if isinstance(action, dict):
        arrays.update({f"action.{k}": np.asarray(v) for k, v in action.items()})
    else:
        arrays["action"] = np.asarray(action)
    meta = dict(world=env.name, spec=repr(env.action_spec), episodes=int(demos.get("episodes", 0)),
                returns=float(demos.get("returns", np.nan)),
                **{f"metric.{k}": float(v) for k, v in demos.get("metrics", {}).items()})
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays, **{k: np.asarray(v) for k, v in meta.items()})


def load(path: str | Path, env: Env) -> dict:
    """The demonstrations of ``path`` for ``env``: ``{"obs", "active", "mask", "action"}`` (the action tree
    of the world's spec) as arrays with the recorded rows first; ``ValueError`` if they do not fit ``env``. A
    relative ``path`` is looked for in the working directory, then in the project's folder."""
    path = Path(path)
    if not path.is_absolute() and not path.is_file() and (ROOT / path).is_file():
        path = ROOT / path  # a path inside the project (a declaration's committed demonstrations)
    if not path.is_file():
        raise ValueError(f"no demonstrations file {str(path)!r}")
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    where = f"demonstrations {str(path)!r}"
    missing = sorted({"obs", "active", "mask", "spec"} - set(data))
    if missing:
        raise ValueError(f"{where} lack {missing}: not a file written by jaxmarl_lab.demos")
    if str(data["spec"]) != repr(env.action_spec):
        raise ValueError(f"{where} were recorded with the action spec {str(data['spec'])}, {env.name}'s is "
                         f"{env.action_spec!r}")
    n = env.n_max
    want = {"obs": (n, *env.obs_shape), "active": (n,), "mask": (n, env.num_actions)}
    for k, shape in want.items():
        if data[k].shape[1:] != shape:
            raise ValueError(f"{where}: {k} has rows of shape {data[k].shape[1:]}, {env.name} needs {shape} "
                             f"(recorded on world {str(data.get('world', '?'))!r})")
    shapes = action_shapes(env.action_spec, n)
    if isinstance(shapes, dict):
        action = {k: data.get(f"action.{k}") for k in shapes}
    else:
        action = data.get("action")
    for got, s in zip(jax.tree.leaves(action, is_leaf=lambda x: x is None), jax.tree.leaves(shapes), strict=True):
        if got is None or got.shape[1:] != s.shape:
            raise ValueError(f"{where}: actions missing or not of shape {s.shape} per row")
    rows = {len(data[k]) for k in want} | {len(a) for a in jax.tree.leaves(action)}
    if len(rows) != 1:
        raise ValueError(f"{where}: the arrays have different numbers of rows {sorted(rows)}")
    return {"obs": data["obs"], "active": data["active"].astype(bool), "mask": data["mask"].astype(bool),
            "action": jax.tree.map(lambda a, s: a.astype(s.dtype), action, shapes)}

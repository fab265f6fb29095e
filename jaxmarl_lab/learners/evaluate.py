"""Evaluation shared by the learners: the returns of a batch of episodes played with a given policy.

    returns = greedy_returns(env, act, key, episodes)  # [episodes]
    stats = greedy_episodes(env, act, key, episodes)  # {"return": [episodes], <world metric>: [episodes], ...}
    returns = trainer_returns(trainer, params, key, episodes, env)  # the trainer's greedy policy
    draws = episode_draws(env, key, episodes, ("n_agents",))  # what each of those episodes drew at reset

with ``act(ts, key, carry, first) -> (actions, carry)`` the (greedy) actions of a batch of
time steps; the trainers' ``greedy_returns(params, key, episodes, env=None)`` methods are
:func:`trainer_returns`, built on the protocol's ``act`` and ``initial_carry``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from envs_jax.core import Env
from envs_jax.wrappers import AutoReset, EpisodeStats

__all__ = ["Act", "default_cap", "episode_draws", "greedy_episodes", "greedy_returns", "trainer_episodes",
           "trainer_returns"]

Act = Callable[[Any, jax.Array, Any, jax.Array], tuple[Any, Any]]

UNLIMITED_CAP = 10_000  # steps, for worlds without a time limit


def default_cap(env: Env) -> int:
    """Steps after which :func:`greedy_returns` stops: the world's ``cfg.max_steps`` (every episode has
    ended by then), or ``UNLIMITED_CAP`` for a world without one."""
    return getattr(getattr(env, "cfg", None), "max_steps", None) or UNLIMITED_CAP


def greedy_returns(env: Env, act: Act, key: jax.Array, episodes: int, carry: Any = None,
                   cap: int | None = None) -> jax.Array:
    """Mean per-agent return ``[episodes]`` of the first episode of each of ``episodes`` parallel envs.

    The envs (``EpisodeStats(AutoReset(env))``) start from ``jax.random.split(key, episodes)`` and
    step with ``act(ts, key, carry, first) -> (actions [episodes, n], carry)`` until every one has
    finished an episode, or for ``cap`` steps (default :func:`default_cap`); an env that has not
    finished one by then reports 0. ``carry`` is the policy's state (recurrent agents' hidden state,
    ``[episodes, ...]``; None for feed-forward ones) and ``first`` ``[episodes]`` says which
    observations start an episode (all at the start, then the previous step's ``ts.done``), where a
    recurrent policy resets. Each step draws ``key, sub = split(key)``; ``act`` gets ``sub`` and the
    envs ``split(sub, episodes)``.
    """
    return greedy_episodes(env, act, key, episodes, carry, cap, maps=False)["return"]


def greedy_episodes(env: Env, act: Act, key: jax.Array, episodes: int, carry: Any = None,
                    cap: int | None = None, maps: bool = True) -> dict[str, jax.Array]:
    """The episodes of :func:`greedy_returns` with the world's metrics: ``{"return": [episodes], name:
    [episodes], ...}``, ``name`` every scalar metric of the world's ``info`` summed over the episode
    (:class:`~envs_jax.wrappers.EpisodeStats`; e.g. Surrounded's ``target_score``), 0 where unfinished;
    and ``"map/<name>"`` for every 2-D entry of the world's ``info`` (a map, e.g. the takeout platform's
    ``locations``), summed over every step of every episode until it ends (unless ``maps`` is False)."""
    world = EpisodeStats(AutoReset(env))
    state, ts = jax.vmap(world.reset)(jax.random.split(key, episodes))
    limit = default_cap(world) if cap is None else cap
    names = list(state.metrics)
    maps = {k: v for k, v in env.info_spec().items() if maps and getattr(v, "ndim", None) == 2}

    def pick(ep: dict) -> dict:
        return {"return": ep["mean_return"], **{k: ep[k] for k in names}}

    def cond(c):
        return ~c[2].all() & (c[3] < limit)

    def body(c):
        state, ts, done, t, stats, k, carry, first = c
        k, sub = jax.random.split(k)
        action, carry = act(ts, sub, carry, first)
        state, ts = jax.vmap(world.step)(jax.random.split(sub, episodes), state, action)
        ep = ts.info["episode"]
        newly = ep["done"] & ~done
        stats = {**jax.tree.map(lambda new, old: jnp.where(newly, new, old), pick(ep), {k: stats[k] for k in pick(ep)}),
                 **{f"map/{m}": stats[f"map/{m}"] + jnp.where(done[:, None, None], 0, ts.info[m]).sum(0)
                    for m in maps}}
        return state, ts, done | ep["done"], t + 1, stats, k, carry, ts.done

    zeros = {k: jnp.zeros(episodes) for k in ("return", *names)}
    zeros.update({f"map/{m}": jnp.zeros(v.shape, jnp.float32) for m, v in maps.items()})
    init = (state, ts, jnp.zeros(episodes, bool), 0, zeros, key, carry, jnp.ones(episodes, bool))
    return jax.lax.while_loop(cond, body, init)[4]


def trainer_returns(trainer: Any, params: Any, key: jax.Array, episodes: int, env: Env,
                    cap: int | None = None) -> jax.Array:
    """:func:`greedy_returns` of a trainer's greedy policy on ``env``: ``trainer.act(..., greedy=True)``
    from ``trainer.initial_carry((episodes, env.n_max))`` (the slots of the test world)."""
    return trainer_episodes(trainer, params, key, episodes, env, cap)["return"]


def trainer_episodes(trainer: Any, params: Any, key: jax.Array, episodes: int, env: Env,
                     cap: int | None = None) -> dict[str, jax.Array]:
    """:func:`greedy_episodes` of a trainer's greedy policy on ``env`` (as :func:`trainer_returns`)."""

    def act(ts, k, carry, first):
        return trainer.act(params, ts, k, carry, first, greedy=True)

    return greedy_episodes(env, act, key, episodes, trainer.initial_carry((episodes, env.n_max)), cap)


def state_field(state: Any, name: str) -> Any:
    """Field ``name`` of a world state, looked up on the state, then under ``.world`` / ``.inner`` (a two-team
    match, a wrapper's state)."""
    seen = [state]
    while seen:
        s = seen.pop(0)
        if hasattr(s, name):
            return getattr(s, name)
        seen += [c for c in (getattr(s, "world", None), getattr(s, "inner", None)) if c is not None]
    raise ValueError(f"{type(state).__name__} has no field {name!r} (looked under .world and .inner too)")


def episode_draws(env: Env, key: jax.Array, episodes: int, fields: tuple[str, ...]) -> dict[str, jax.Array]:
    """``{field: [episodes]}``: the world state fields (counts drawn per episode) of the episodes that
    :func:`greedy_returns` plays from ``key``: the same resets, ``env.reset`` of ``split(key, episodes)``."""
    states, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(key, episodes))  # one program, not op by op
    return {f: state_field(states, f) for f in fields}

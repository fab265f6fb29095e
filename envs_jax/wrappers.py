"""Wrappers shared by every world: auto-reset, episode statistics.

* :class:`AutoReset` starts a new episode inside ``step`` when the current one ends,
  with ``jnp.where`` (so it is safe under ``vmap``) and observes only once per step.
* :class:`EpisodeStats` accumulates per-agent returns, lengths and the world's own
  metrics and reports them in ``info["episode"]`` on the step an episode ends.

Wrappers forward the world's spaces and metadata, ``optimal_return`` and the two-team
worlds' ``opponent_params`` / ``with_opponent_params`` (taking and giving their own state).
The two-team machinery (:class:`TwoTeamEnv`, the opponents) lives in :mod:`envs_jax.teams`
and is re-exported here.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.batching import select, when_any, when_some
from envs_jax.core import Array, Env, Step, TimeStep, View
from envs_jax.teams import (
    Match,
    Opponent,
    PolicyOpponent,
    RandomOpponent,
    ScriptedOpponent,
    Team,
    TeamStep,
    TwoTeamEnv,
    uniform_legal,
)

__all__ = ["Wrapper", "AutoReset", "EpisodeStats", "StatsState",
           # re-exported from envs_jax.teams, their former home
           "Match", "Opponent", "PolicyOpponent", "RandomOpponent", "ScriptedOpponent", "Team", "TeamStep",
           "TwoTeamEnv", "uniform_legal"]


class Wrapper(Env):
    """Forwards everything to the wrapped environment."""

    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    # the protocol's static attributes have class-level defaults on Env, so forward them explicitly
    name = property(lambda self: self.env.name)
    n_max = property(lambda self: self.env.n_max)
    obs_shape = property(lambda self: self.env.obs_shape)
    obs_dtype = property(lambda self: self.env.obs_dtype)
    obs_scale = property(lambda self: self.env.obs_scale)
    num_actions = property(lambda self: self.env.num_actions)
    action_spec = property(lambda self: self.env.action_spec)
    state_shape = property(lambda self: self.env.state_shape)
    max_steps = property(lambda self: self.env.max_steps)
    agent_range = property(lambda self: self.env.agent_range)
    obs_channels = property(lambda self: self.env.obs_channels)
    pos_extent = property(lambda self: self.env.pos_extent)

    def init_state(self, key: Array) -> Any:
        return self.env.init_state(key)

    def transition(self, key: Array, state: Any, actions: Array) -> tuple[Any, Step]:
        return self.env.transition(key, state, actions)

    def observe(self, state: Any) -> View:
        return self.env.observe(state)

    def carry_over(self, old: Any, new: Any) -> Any:
        return self.env.carry_over(old, new)

    def info_spec(self) -> dict:
        return self.env.info_spec()

    def optimal_return(self, state: Any) -> Array:
        return self.env.optimal_return(state)

    def opponent_params(self, state: Any) -> Any:
        """Two-team worlds: the opponent's parameters in ``state`` (:mod:`envs_jax.teams`)."""
        return self.env.opponent_params(state)

    def with_opponent_params(self, state: Any, params: Any) -> Any:
        """Two-team worlds: ``state`` with the opponent's parameters replaced (:mod:`envs_jax.teams`)."""
        return self.env.with_opponent_params(state, params)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"


class AutoReset(Wrapper):
    """Reset inside ``step`` when an episode ends (``where``-based, vmap-safe).

    The reset goes through :func:`envs_jax.batching.when_some`: under ``vmap`` it is a
    per-env ``where``, but the reset is only computed on steps where some episode of
    the batch ends instead of on every step (a plain ``where`` or ``lax.cond`` under
    ``vmap`` computes it every step); for a world with a ``reset_share`` (a costly reset),
    only for the envs whose episode ended while they are at most that share of the batch.
    The returned time step carries the reward and done flags of the finished episode
    and the first observation of the next. With ``final=True``, ``info["final"]`` is
    the :class:`View` (obs, active, action mask, global state) of the state the step
    reached before any reset, i.e. the last view of a finished episode, for
    bootstrapping truncated episodes; it is only computed on steps where an episode
    ends (otherwise it equals the time step's own view).
    """

    def __init__(self, env: Env, final: bool = False):
        super().__init__(env)
        self.final = final

    def step(self, key: Array, state: Any, actions: Array) -> tuple[Any, TimeStep]:
        k_step, k_reset = jax.random.split(key)
        after, out = self.env.transition(k_step, state, actions)
        done = out.terminated | out.truncated
        # the episode's key is a split of the reset key, as it always was (same episodes for a given key)
        fresh = lambda k, old: self.env.carry_over(old, self.env.init_state(jax.random.split(k)[1]))
        nxt = when_some(done, fresh, after, k_reset, after, share=self.env.reset_share)
        view = self.env.observe(nxt)
        if self.final:
            out = out.replace(info={**out.info, "final": when_any(done, self.env.observe, view, after)})
        return nxt, self._timestep(view, out)

    def info_spec(self) -> dict:
        spec = self.env.info_spec()
        if self.final:
            view = jax.eval_shape(self.env.observe, jax.eval_shape(self.env.init_state, jax.random.key(0)))
            spec = {**spec, "final": jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), view)}
        return spec


@struct.dataclass
class StatsState:
    inner: Any
    returns: Array  # [n_max] running per-agent return
    present: Array  # [n_max] bool, slot active at some point this episode
    length: Array  # []
    metrics: dict  # running sums of the world's scalar metrics


class EpisodeStats(Wrapper):
    """Episode statistics in ``info["episode"]``, valid where ``info["episode"]["done"]``.

    Reports ``return`` (per agent, ``[n_max]``), ``mean_return`` (average over the
    agents of that episode, the papers' "average per-agent episode reward"),
    ``length``, ``n_agents`` and the episode sum of every scalar metric of the world.
    """

    def _fresh(self, inner: Any, ts: TimeStep) -> StatsState:
        metrics = {k: jnp.zeros_like(v, jnp.float32) for k, v in self._scalars(ts.info).items()}
        return StatsState(inner=inner, returns=jnp.zeros(self.n_max, jnp.float32), present=ts.active,
                          length=jnp.zeros((), jnp.int32), metrics=metrics)

    @staticmethod
    def _scalars(info: dict) -> dict:
        return {k: v for k, v in info.items() if k != "episode" and getattr(v, "ndim", None) == 0}

    def reset(self, key: Array) -> tuple[StatsState, TimeStep]:
        inner, ts = self.env.reset(key)
        st = self._fresh(inner, ts)
        return st, ts.replace(info={**ts.info, "episode": self._report(st, jnp.asarray(False))})

    def _report(self, st: StatsState, done: Array) -> dict:
        n = jnp.maximum(st.present.sum(), 1)
        return {"done": done, "return": st.returns, "mean_return": (st.returns * st.present).sum() / n,
                "length": st.length, "n_agents": st.present.sum(), **st.metrics}

    def step(self, key: Array, state: StatsState, actions: Array) -> tuple[StatsState, TimeStep]:
        inner, ts = self.env.step(key, state.inner, actions)
        done = ts.terminated | ts.truncated
        ended = state.replace(
            returns=state.returns + ts.reward,
            length=state.length + 1,
            metrics={k: state.metrics[k] + v.astype(jnp.float32) for k, v in self._scalars(ts.info).items()},
        )
        report = self._report(ended, done)
        cont = ended.replace(inner=inner, present=ended.present | ts.active)
        st = select(done, self._fresh(inner, ts), cont)
        return st, ts.replace(info={**ts.info, "episode": report})

    def init_state(self, key: Array) -> Any:  # pragma: no cover - stats wrap the step level only
        raise TypeError("EpisodeStats wraps reset/step; put AutoReset inside it")

    def info_spec(self) -> dict:
        return self.env.info_spec()

    def optimal_return(self, state: StatsState) -> Array:
        return self.env.optimal_return(state.inner)

    def opponent_params(self, state: StatsState) -> Any:
        return self.env.opponent_params(state.inner)

    def with_opponent_params(self, state: StatsState, params: Any) -> StatsState:
        return state.replace(inner=self.env.with_opponent_params(state.inner, params))

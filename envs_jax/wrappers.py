"""Wrappers shared by every world: auto-reset, episode statistics, opponents.

* :class:`AutoReset` starts a new episode inside ``step`` when the current one ends,
  with ``jnp.where`` (so it is safe under ``vmap``) and observes only once per step.
* :class:`EpisodeStats` accumulates per-agent returns, lengths and the world's own
  metrics and reports them in ``info["episode"]`` on the step an episode ends.
* :class:`TwoTeamEnv` is the one mechanism by which a two-team world exposes its
  learning team as the agent axis while the other team follows an :class:`Opponent`
  (``"random"``, one of the world's scripted policies by name, or a policy with
  parameters, for self-play).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.batching import select, when_any
from envs_jax.core import Array, Env, Step, TimeStep, View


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

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"


class AutoReset(Wrapper):
    """Reset inside ``step`` when an episode ends (``where``-based, vmap-safe).

    The reset goes through :func:`envs_jax.batching.when_any`: under ``vmap`` it is a
    per-env ``where``, but the reset is only computed on steps where some episode of
    the batch ends instead of on every step (a plain ``where`` or ``lax.cond`` under
    ``vmap`` computes it every step).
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
        nxt = when_any(done, fresh, after, k_reset, after)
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


# ----------------------------------------------------------------------------- opponents
class Opponent:
    """Chooses the actions of the non-learning team of a two-team world.

    ``params`` is kept in the environment state (``state.opponent``), so a learner can
    swap in new parameters for self-play with ``state.replace(opponent=...)``; they
    survive automatic resets.
    """

    needs_obs: bool = False
    params: Any = None

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        raise NotImplementedError


def uniform_legal(key: Array, mask: Array) -> Array:
    """One uniformly random legal action per row of ``mask [n, A]`` (one uniform per row)."""
    count = mask.sum(-1)
    k = (jax.random.uniform(key, count.shape) * count).astype(jnp.int32)
    seen, idx = jnp.zeros_like(k), jnp.zeros_like(k)
    for a in range(mask.shape[-1]):  # idx counts the actions before the k-th legal one (one fused loop on CPU,
        seen = seen + mask[:, a]  # where cumsum and argmax over the short action axis cost 3x as much)
        idx = idx + (seen <= k)
    return idx


class RandomOpponent(Opponent):
    """Uniformly random legal actions."""

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return uniform_legal(key, view.action_mask)


class ScriptedOpponent(Opponent):
    """A hand-written policy ``fn(key, view, world) -> actions`` provided by the world."""

    def __init__(self, fn: Callable, needs_obs: bool = True):
        self.fn = fn
        self.needs_obs = needs_obs

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return self.fn(key, view, world)


class PolicyOpponent(Opponent):
    """A parameterised policy: ``apply_fn(params, obs, action_mask, key) -> actions``."""

    needs_obs = True

    def __init__(self, apply_fn: Callable, params: Any):
        self.apply_fn = apply_fn
        self.params = params

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return self.apply_fn(params, view.obs, view.action_mask, key).astype(jnp.int32)


@struct.dataclass
class Match:
    """State of a two-team world: the world itself and the opponent's parameters."""

    world: Any
    opponent: Any


class TwoTeamEnv(Env):
    """A two-team world seen from team 0; team 1 is driven by ``opponent``.

    Worlds implement ``init_world``, ``transition_teams(key, world, actions, opp_actions)``
    and ``observe_team(world, team, with_obs)``; ``scripted`` maps names to scripted
    policies of team 1 usable as ``opponent="<name>"``.
    """

    scripted: dict[str, Callable] = {}

    def _set_opponent(self, opponent: str | Opponent) -> None:
        if isinstance(opponent, Opponent):
            self.opponent = opponent
        elif opponent == "random":
            self.opponent = RandomOpponent()
        elif isinstance(opponent, str) and opponent in self.scripted:
            self.opponent = ScriptedOpponent(getattr(self, self.scripted[opponent]))
        else:
            known = ["random", *self.scripted]
            raise ValueError(f"opponent must be one of {known} or an Opponent, got {opponent!r}")

    def init_world(self, key: Array) -> Any:
        raise NotImplementedError

    def transition_teams(self, key: Array, world: Any, actions: Array, opp_actions: Array) -> tuple[Any, Step]:
        raise NotImplementedError

    def observe_team(self, world: Any, team: int, with_obs: bool = True) -> View:
        raise NotImplementedError

    def init_state(self, key: Array) -> Match:
        return Match(world=self.init_world(key), opponent=self.opponent.params)

    def transition(self, key: Array, state: Match, actions: Array) -> tuple[Match, Step]:
        k_opp, k_step = jax.random.split(key)
        view = self.observe_team(state.world, 1, with_obs=self.opponent.needs_obs)
        opp = self.opponent.act(k_opp, state.opponent, view, state.world)
        world, out = self.transition_teams(k_step, state.world, actions, opp)
        return state.replace(world=world), out

    def observe(self, state: Match) -> View:
        return self.observe_team(state.world, 0)

    def carry_over(self, old: Match, new: Match) -> Match:
        return new.replace(opponent=old.opponent)

"""A world's team as one ``brax.envs.Env``, so that brax's own training agents train on it.

    from brax.training.agents.ppo import train as ppo
    env = brax_env("reach", continuous_only=True)              # envs_jax.make(name, **overrides), wrapped
    make_policy, params, metrics = ppo.train(env, num_timesteps=100_000, episode_length=env.episode_length,
                                             num_envs=64, ...)

How our protocol maps onto brax's single-agent one:

* the whole team is one brax agent: the observation is every slot's observation (float32, times
  the world's ``obs_scale``) flattened and concatenated, followed by the slots' ``active`` flags
  (``observation_size = n_max * prod(obs_shape) + n_max``); the action is every slot's action,
  ``action_size = n_max * prod(shape)``;
* actions: the world's action spec must be a single :class:`~envs_jax.core.Box` (brax's agents
  act in ``[-1, 1]``; a spec with a Discrete leaf raises ``ValueError``). Each entry is clipped to
  ``[-1, 1]`` and mapped linearly onto ``[low, high]``; inactive slots' actions are ignored, as
  the protocol says;
* reward: the mean over the agents that acted of their rewards (the team's mean reward);
* ``done``: the world's ``terminated or truncated``, as 1.0. Give brax's ``episode_length`` the
  world's time limit (``env.episode_length``, its ``max_steps``) so that brax's own time limit
  and truncation flag agree with the world's;
* ``metrics``: the world's scalar ``info`` entries (float32), which brax sums per episode;
* randomness: the world's state is ``pipeline_state``; the key of its steps lives in
  ``info["rng"]``, which brax's auto-reset keeps, so the steps after a reset draw fresh keys
  (brax resets an env to the start state it first drew, as it does for its own envs).

Needs brax (``pip install -e ".[brax]"``; the ``dev`` extra has it). Nothing on the core path imports it.
brax 0.14.2, the newest release, calls ``jax.device_put_replicated``, which JAX 0.10 removed from its
namespace (the function itself is still in ``jax._src.api``): importing this module puts it back under
that name when it is missing, and changes nothing else.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env as BraxBase
from brax.envs.base import State

from envs_jax.core import Box, Env, agent_mean
from envs_jax.registry import make

__all__ = ["BraxWorld", "brax_env"]

try:
    jax.device_put_replicated  # noqa: B018
except AttributeError:  # brax 0.14.2 (the newest) replicates its training state with it; JAX 0.10 dropped the name
    from jax._src.api import device_put_replicated

    jax.device_put_replicated = device_put_replicated


class BraxWorld(BraxBase):
    """A world of :mod:`envs_jax` behind brax's ``Env`` API (see the module docstring)."""

    def __init__(self, world: Env) -> None:
        spec = world.action_spec
        if not isinstance(spec, Box):
            raise ValueError(f"brax's agents act in one continuous box, but {world.name}'s action spec is "
                             f"{spec!r}; give the world a plain Box spec (e.g. reach with continuous_only=True)")
        self.world, self.box = world, spec
        self.n_obs = math.prod(world.obs_shape)
        self.n_act = math.prod(spec.shape)
        self.episode_length = world.max_steps

    # --- brax's API ---------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        k_reset, k_steps = jax.random.split(rng)
        world_state, ts = self.world.reset(k_reset)
        metrics = self._metrics(ts.info)
        return State(pipeline_state=world_state, obs=self._obs(ts), reward=jnp.zeros((), jnp.float32),
                     done=jnp.zeros((), jnp.float32), metrics=metrics, info={"rng": k_steps})

    def step(self, state: State, action: jax.Array) -> State:
        rng, key = jax.random.split(state.info["rng"])
        unit = (jnp.clip(action.astype(jnp.float32), -1.0, 1.0) + 1.0) / 2.0
        actions = (self.box.low + unit * (self.box.high - self.box.low)).reshape(self.world.n_max, *self.box.shape)
        world_state, ts = self.world.step(key, state.pipeline_state, actions)
        acted = state.obs[-self.world.n_max:] > 0.5  # the active flags the agents saw (brax resets obs too)
        reward = agent_mean(ts.reward, acted)
        return state.replace(pipeline_state=world_state, obs=self._obs(ts), reward=reward,
                             done=ts.done.astype(jnp.float32), metrics={**state.metrics, **self._metrics(ts.info)},
                             info={**state.info, "rng": rng})

    @property
    def observation_size(self) -> int:
        return self.world.n_max * (self.n_obs + 1)

    @property
    def action_size(self) -> int:
        return self.world.n_max * self.n_act

    @property
    def backend(self) -> str:
        return "envs_jax"

    # --- helpers ------------------------------------------------------------------
    def _obs(self, ts: Any) -> jax.Array:
        obs = ts.obs.astype(jnp.float32).reshape(self.world.n_max, self.n_obs) * self.world.obs_scale
        return jnp.concatenate([obs.reshape(-1), ts.active.astype(jnp.float32)])

    @staticmethod
    def _metrics(info: dict) -> dict[str, jax.Array]:
        return {k: jnp.asarray(v, jnp.float32) for k, v in info.items() if jnp.ndim(v) == 0}


def brax_env(name: str, **overrides: Any) -> BraxWorld:
    """The registered world ``name`` (built with ``overrides``) as a ``brax.envs.Env``."""
    return BraxWorld(make(name, **overrides))

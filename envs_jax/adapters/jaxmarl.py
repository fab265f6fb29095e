"""A JaxMARL ``MultiAgentEnv`` seen through our protocol (:mod:`envs_jax.core`).

    env = JaxMARLEnv("MPE_simple_spread_v3")            # jaxmarl.make(name, **kwargs)
    env = JaxMARLEnv(jaxmarl.make("MPE_simple_spread_v3"))
    trainer = make_train(ValueConfig(algo="qmix", recurrent="gru"), env)

How the JaxMARL API maps onto ours:

* agents: ``env.agents`` in order on the slot axis, ``n_max = num_agents``; JaxMARL's
  agent sets are fixed, so ``active`` is always all True;
* observations: float32 (``obs_scale`` 1); when every agent's observation has the same
  shape it is kept, otherwise each is flattened and zero-padded to the largest size (as
  JaxMARL's ``CTRolloutManager`` pads);
* actions: discrete spaces only (anything else raises ``ValueError``); ``num_actions`` is
  the largest action count. The action mask is ``get_avail_actions`` where the env
  implements it, else all True, and always False past an agent's own action count; an
  action outside an agent's own range (only possible for agents with fewer actions than
  ``num_actions``) is replaced by action 0;
* reward: the agents' own rewards, ``[n_max]`` float32;
* global ``state``: the env's ``obs["world_state"]`` when it returns one (SMAX), else the
  concatenation of the agents' raw observations, as ``CTRolloutManager`` builds it;
* episode end: JaxMARL reports the time limit as ``dones["__all__"]``. When the env has a
  ``max_steps`` and its state a ``step`` counter, an end with ``state.step >= max_steps``
  is reported as ``truncated`` (bootstrap) and any other end as ``terminated``; an episode
  that ends naturally on the very step the limit is hit also counts as truncated (JaxMARL
  does not say which it was). ``split_time_limit=False``, or an env without that counter,
  reports every end as ``terminated``, which is what JaxMARL's own baselines learn from.
  (MPE: ``done = step >= max_steps`` is evaluated before the step counter increments, so
  an MPE episode lasts ``max_steps + 1 = 26`` steps, all of them truncated). The env's own
  value is ``jaxmarl_max_steps``; the protocol's ``max_steps`` is None, since what a
  JaxMARL ``max_steps`` bounds differs between its envs;
* metadata: ``agent_range`` is ``(n_max, n_max)``; no observation channel names, no
  positions, no known optimal return;
* resets: ``transition`` calls JaxMARL's ``step_env`` (no built-in auto-reset), so
  :class:`envs_jax.wrappers.AutoReset` resets with the env's own ``reset``;
* ``info``: empty (JaxMARL's info dicts differ per env).

JaxMARL is imported lazily; it comes with the ``bench`` extra (``pip install -e ".[bench]"``).
"""

from __future__ import annotations

import importlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Env, Step, View


def _import_jaxmarl():
    try:
        return importlib.import_module("jaxmarl")
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "JaxMARLEnv needs the `jaxmarl` package: install the bench extra with "
            "`pip install -e \".[bench]\"` (or `make bench-train`)"
        ) from e


@struct.dataclass
class JaxMARLState:
    inner: Any  # the JaxMARL env state
    obs: Array  # [n_max, *obs_shape] float32, the agents' last observations
    state: Array  # [state_dim] float32, the global state of the last observation


class JaxMARLEnv(Env):
    """A JaxMARL ``MultiAgentEnv`` as an :class:`envs_jax.core.Env`; see the module docstring."""

    obs_dtype = jnp.float32
    obs_scale = 1.0

    def __init__(self, name_or_env: Any, *, split_time_limit: bool = True, **kwargs: Any):
        if isinstance(name_or_env, str):
            jaxmarl = _import_jaxmarl()
            env = jaxmarl.make(name_or_env, **kwargs)
            self.name = f"jaxmarl:{name_or_env}"
        else:
            if kwargs:
                raise ValueError(f"keyword options {sorted(kwargs)} are for jaxmarl.make; pass a name, not an env")
            env = name_or_env
            self.name = f"jaxmarl:{getattr(env, 'name', type(env).__name__)}"
        self.jaxmarl_env = env
        self.agents = tuple(env.agents)
        self.n_max = len(self.agents)
        if self.n_max < 1:
            raise ValueError("the JaxMARL env has no agents")

        sizes = []
        for a in self.agents:
            space = env.action_space(a)
            n = getattr(space, "n", None)
            if type(space).__name__ != "Discrete" or not isinstance(n, int | np.integer):
                raise ValueError(f"JaxMARLEnv supports discrete action spaces only; agent {a!r} has "
                                 f"{type(space).__name__}{getattr(space, 'shape', '')}")
            sizes.append(int(n))
        self.action_sizes = tuple(sizes)
        self.num_actions = max(sizes)

        obs, inner = jax.eval_shape(env.reset, jax.random.key(0))
        shapes = [tuple(obs[a].shape) for a in self.agents]
        self._pad = len(set(shapes)) > 1
        self.obs_shape = (max(int(np.prod(s)) for s in shapes),) if self._pad else shapes[0]
        self._world_state = isinstance(obs, dict) and "world_state" in obs
        state_dim = int(np.prod(obs["world_state"].shape)) if self._world_state else sum(int(np.prod(s))
                                                                                          for s in shapes)
        self.state_shape = (state_dim,)

        try:
            jax.eval_shape(env.get_avail_actions, inner)
            self._avail = True
        except NotImplementedError:
            self._avail = False
        self._own = np.arange(self.num_actions)[None, :] < np.asarray(sizes)[:, None]  # [n, A]
        self.agent_range = (self.n_max, self.n_max)
        self.jaxmarl_max_steps = getattr(env, "max_steps", None)
        self.split_time_limit = (bool(split_time_limit) and self.jaxmarl_max_steps is not None
                                 and hasattr(inner, "step"))

    # ----- pieces -------------------------------------------------------------------
    def _stack_obs(self, obs: dict) -> Array:
        if not self._pad:
            return jnp.stack([obs[a] for a in self.agents]).astype(jnp.float32)
        size = self.obs_shape[0]
        rows = [jnp.ravel(obs[a]).astype(jnp.float32) for a in self.agents]
        return jnp.stack([jnp.pad(r, (0, size - r.shape[0])) for r in rows])

    def _global_state(self, obs: dict) -> Array:
        if self._world_state:
            return jnp.ravel(obs["world_state"]).astype(jnp.float32)
        return jnp.concatenate([jnp.ravel(obs[a]) for a in self.agents]).astype(jnp.float32)

    def _wrap(self, inner: Any, obs: dict) -> JaxMARLState:
        return JaxMARLState(inner=inner, obs=self._stack_obs(obs), state=self._global_state(obs))

    def action_mask(self, inner: Any) -> Array:
        own = jnp.asarray(self._own)
        if not self._avail:
            return own
        avail = self.jaxmarl_env.get_avail_actions(inner)
        rows = [jnp.pad(jnp.asarray(avail[a]).astype(bool), (0, self.num_actions - n))
                for a, n in zip(self.agents, self.action_sizes, strict=True)]
        return jnp.stack(rows) & own

    # ----- the protocol -------------------------------------------------------------
    def init_state(self, key: Array) -> JaxMARLState:
        obs, inner = self.jaxmarl_env.reset(key)
        return self._wrap(inner, obs)

    def transition(self, key: Array, state: JaxMARLState, actions: Array) -> tuple[JaxMARLState, Step]:
        actions = jnp.asarray(actions)
        acts = {a: jnp.where(actions[i] < n, actions[i], 0).astype(jnp.int32) if n < self.num_actions
                else actions[i].astype(jnp.int32)
                for i, (a, n) in enumerate(zip(self.agents, self.action_sizes, strict=True))}
        obs, inner, rewards, dones, _ = self.jaxmarl_env.step_env(key, state.inner, acts)
        done = jnp.asarray(dones["__all__"], bool)
        if self.split_time_limit:
            truncated = done & (inner.step >= self.jaxmarl_max_steps)
        else:
            truncated = jnp.asarray(False)
        reward = jnp.stack([jnp.asarray(rewards[a], jnp.float32) for a in self.agents])
        return self._wrap(inner, obs), Step(reward=reward, terminated=done & ~truncated, truncated=truncated,
                                            info={})

    def observe(self, state: JaxMARLState) -> View:
        return View(obs=state.obs, active=jnp.ones(self.n_max, bool), action_mask=self.action_mask(state.inner),
                    state=state.state)

"""Every registered world as a JaxMARL ``MultiAgentEnv``, so that JaxMARL's own baseline scripts train on it.

    env = multi_agent_env("pursuit", n_wolves=(8, 20))        # envs_jax.make(name, **overrides), wrapped
    obs, state = env.reset(key)                               # {"agent_0": float32 [obs_dim], ...}
    obs, state, rewards, dones, infos = env.step(key, state, {a: 0 for a in env.agents})

How our protocol maps onto JaxMARL's dict-per-agent one:

* agents: the world's slots, ``agent_0 ... agent_<n_max - 1>`` (``num_agents = n_max``, one class
  ``agent_classes == {"agent": agents}``); every slot is always in ``agents``, as JaxMARL's envs keep
  a fixed set. A slot inactive at the start or after leaving sees zeros and is ``done``;
* observations: each agent's view as float32 times the world's ``obs_scale``, flattened to a vector
  (JaxMARL's baselines read flat vectors; ``flatten=False`` keeps the view's shape). Worlds with a
  global state add it as ``obs["world_state"]``, as JaxMARL's SMAX does;
* actions: ``Discrete(num_actions)`` or a single ``Box`` (a mixed spec raises ``ValueError``);
  ``get_avail_actions(state)`` is the world's action mask per agent (int32 0/1), and actions of
  inactive slots are ignored, as the protocol says;
* rewards: each agent's own; ``dones[agent]`` is ``not active`` after the step or the episode's end,
  ``dones["__all__"]`` the episode's end (terminated or truncated: JaxMARL has one flag);
* ``step(key, state, actions, reset_state=None)`` is JaxMARL's: it splits ``key`` into the step's key
  and the reset's, runs ``step_env`` and, where ``dones["__all__"]``, returns the reset episode (or
  ``reset_state``) instead;
* ``infos``: the world's per-step metrics as ``[num_agents]`` arrays (a scalar repeated per agent), the
  shape JaxMARL's ``LogWrapper`` and baselines mask with ``infos["returned_episode"]``.

With ``jaxmarl`` installed (the ``bench`` extra) the class subclasses ``jaxmarl.environments.MultiAgentEnv``
and its spaces are JaxMARL's, so JaxMARL's wrappers (``LogWrapper``, ``CTRolloutManager``) take it.
Without it, a base with the same ``step`` and spaces with the same fields (``n``, ``shape``, ``low``,
``high``, ``sample``) stand in, so the bridge works on the core dependencies alone.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.core import Box, Discrete, Env
from envs_jax.registry import make

__all__ = ["JaxMARLWorld", "multi_agent_env"]


def _jaxmarl() -> Any | None:
    try:
        return importlib.import_module("jaxmarl.environments")
    except ImportError:
        return None


class _Discrete:
    """JaxMARL's ``Discrete`` space, where jaxmarl is absent."""

    def __init__(self, n: int, dtype: Any = jnp.int32):
        self.n, self.shape, self.dtype = n, (), dtype

    def sample(self, rng: jax.Array) -> jax.Array:
        return jax.random.randint(rng, self.shape, 0, self.n, self.dtype)


class _Box:
    """JaxMARL's ``Box`` space, where jaxmarl is absent."""

    def __init__(self, low: float, high: float, shape: tuple[int, ...], dtype: Any = jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype

    def sample(self, rng: jax.Array) -> jax.Array:
        return jax.random.uniform(rng, self.shape, self.dtype, self.low, self.high)


class _Base:
    """JaxMARL's ``MultiAgentEnv`` contract (agents, spaces, the auto-resetting ``step``), where jaxmarl is absent."""

    def __init__(self, num_agents: int):
        self.num_agents = num_agents
        self.agents = [f"agent_{i}" for i in range(num_agents)]
        self.observation_spaces: dict[str, Any] = {}
        self.action_spaces: dict[str, Any] = {}

    def step(self, key: jax.Array, state: Any, actions: dict, reset_state: Any = None):
        key, key_reset = jax.random.split(key)
        obs_st, state_st, rewards, dones, infos = self.step_env(key, state, actions)
        if reset_state is None:
            obs_re, state_re = self.reset(key_reset)
        else:
            state_re, obs_re = reset_state, self.get_obs(reset_state)
        pick = lambda a, b: jax.lax.select(dones["__all__"], a, b)  # noqa: E731
        return jax.tree.map(pick, obs_re, obs_st), jax.tree.map(pick, state_re, state_st), rewards, dones, infos

    def observation_space(self, agent: str) -> Any:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self.action_spaces[agent]


_JM = _jaxmarl()
_BASE = _JM.MultiAgentEnv if _JM is not None else _Base
_SPACES = (_JM.spaces.Discrete, _JM.spaces.Box) if _JM is not None else (_Discrete, _Box)


class JaxMARLWorld(_BASE):  # type: ignore[misc, valid-type]
    """A world of :mod:`envs_jax` behind JaxMARL's ``MultiAgentEnv`` API (see the module docstring)."""

    def __init__(self, world: Env, flatten: bool = True) -> None:
        super().__init__(num_agents=world.n_max)
        spec = world.action_spec
        if not isinstance(spec, Discrete | Box):
            raise ValueError(f"JaxMARL's agents take one Discrete or Box action, but {world.name}'s action spec is "
                             f"{spec!r}")
        self.world, self.flatten = world, flatten
        discrete, box = _SPACES
        scale = float(world.obs_scale)
        low, high = (0.0, 255.0 * scale) if jnp.issubdtype(world.obs_dtype, jnp.integer) else (-np.inf, np.inf)
        shape = (math.prod(world.obs_shape),) if flatten else tuple(world.obs_shape)
        act = discrete(spec.n) if isinstance(spec, Discrete) else box(spec.low, spec.high, spec.shape)
        self.observation_spaces = {a: box(low, high, shape) for a in self.agents}
        self.action_spaces = {a: act for a in self.agents}

    @property
    def name(self) -> str:
        return self.world.name

    @property
    def agent_classes(self) -> dict[str, list[str]]:
        return {"agent": list(self.agents)}

    # --- JaxMARL's API -------------------------------------------------------------
    def reset(self, key: jax.Array) -> tuple[dict, Any]:
        state, ts = self.world.reset(key)
        return self._obs(ts), state

    def step_env(self, key: jax.Array, state: Any, actions: dict) -> tuple[dict, Any, dict, dict, dict]:
        acts = jnp.stack([jnp.asarray(actions[a]) for a in self.agents])
        acts = acts.astype(jnp.int32) if isinstance(self.world.action_spec, Discrete) else acts.astype(jnp.float32)
        state, ts = self.world.step(key, state, acts)
        rewards = {a: ts.reward[i] for i, a in enumerate(self.agents)}
        dones = {a: ~ts.active[i] | ts.done for i, a in enumerate(self.agents)}
        return self._obs(ts), state, rewards, {**dones, "__all__": ts.done}, self._infos(ts.info)

    def get_obs(self, state: Any) -> dict:
        return self._obs(self.world.observe(state))

    def get_avail_actions(self, state: Any) -> dict:
        mask = self.world.observe(state).action_mask.astype(jnp.int32)
        return {a: mask[i] for i, a in enumerate(self.agents)}

    # --- helpers ---------------------------------------------------------------------
    def _infos(self, info: dict) -> dict:
        """The world's metrics as ``[num_agents]`` arrays (scalars repeated; per-slot ones kept; others left out)."""
        n = self.num_agents
        out = {}
        for k, v in info.items():
            if isinstance(v, dict):  # nested metrics have no per-agent form
                continue
            v = jnp.asarray(v)
            if v.ndim == 0 or v.shape == (n,):
                out[k] = jnp.broadcast_to(v, (n,))
        return out

    def _obs(self, view: Any) -> dict:
        obs = view.obs.astype(jnp.float32) * self.world.obs_scale
        if self.flatten:
            obs = obs.reshape(self.world.n_max, -1)
        out = {a: obs[i] for i, a in enumerate(self.agents)}
        if view.state is not None:
            out["world_state"] = view.state.astype(jnp.float32).reshape(-1)
        return out


def multi_agent_env(name: str, flatten: bool = True, **overrides: Any) -> JaxMARLWorld:
    """The registered world ``name`` (built with ``overrides``) as a JaxMARL ``MultiAgentEnv``."""
    return JaxMARLWorld(make(name, **overrides), flatten=flatten)

"""Every registered world as a PettingZoo ``ParallelEnv`` (NumPy in, NumPy out; the world runs jitted).

    env = parallel_env("pursuit", map_size=30)                 # envs_jax.make(name, **overrides), wrapped
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample(infos[a]["action_mask"]) for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
    frame = env.render()                                       # RGB of the world (render_mode="rgb_array")

How our protocol maps onto PettingZoo's:

* agents: the world's slots as ``possible_agents`` (``"<name>_<slot>"``, the name from ``agent_name``,
  default ``"agent"``); ``agents`` are the slots active now: a slot inactive at the start of an
  episode never appears, and one that becomes inactive (left, died) is reported terminated on that
  step and then dropped;
* spaces: ``Box(0, 255, obs_shape, uint8)`` for the grid worlds' views (multiply by the world's
  ``obs_scale`` for their meaning), ``Box(-inf, inf, obs_shape, float32)`` otherwise; actions are
  ``Discrete``, ``Box`` or a ``Dict`` of those, as the world's ``action_spec``; ``infos[agent]``
  holds its ``action_mask``;
* rewards: each agent's own; the episode ends for every agent at once: ``terminations`` where the
  world terminated (or the agent left), ``truncations`` at the time limit, then ``agents`` is empty;
* ``reset(seed)`` draws the episode from ``jax.random.PRNGKey(seed)`` (no seed: a random one) and
  every step from keys split off it, so a seed fixes the whole episode given the actions;
* the world's global state is ``env.state()``.

Needs PettingZoo (``pip install -e ".[pettingzoo]"``; the ``dev`` extra has it).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from envs_jax.core import Box, Discrete, Env, spec_leaves
from envs_jax.registry import make

__all__ = ["ParallelWorld", "parallel_env"]


def _space(leaf: Discrete | Box) -> spaces.Space:
    if isinstance(leaf, Discrete):
        return spaces.Discrete(leaf.n)
    return spaces.Box(leaf.low, leaf.high, leaf.shape, np.float32)


class ParallelWorld(ParallelEnv):
    """A world of :mod:`envs_jax` behind PettingZoo's parallel API (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "name": "envs_jax", "is_parallelizable": True}

    def __init__(self, world: Env, render_mode: str | None = None, agent_name: str = "agent") -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.world, self.render_mode = world, render_mode
        self.metadata = {**self.metadata, "name": world.name}
        self.possible_agents = [f"{agent_name}_{i}" for i in range(world.n_max)]
        self.agents: list[str] = []
        self._slot = {a: i for i, a in enumerate(self.possible_agents)}
        if np.dtype(world.obs_dtype) == np.uint8:
            obs = spaces.Box(0, 255, world.obs_shape, np.uint8)
        else:
            obs = spaces.Box(-np.inf, np.inf, world.obs_shape, np.float32)
        spec = world.action_spec
        spec_leaves(spec)
        act = spaces.Dict({k: _space(v) for k, v in spec.items()}) if isinstance(spec, dict) else _space(spec)
        self._obs_space, self._act_space = obs, act
        self._reset, self._step = jax.jit(world.reset), jax.jit(world.step)
        self._key = self._state = self._ts = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _infos(self, ts: Any, agents: list[str]) -> dict[str, dict]:
        """Each agent's ``action_mask`` (for a ``Dict`` action space, a dict: the Discrete leaf's mask, None for
        the Box leaves, as ``Dict.sample(mask)`` takes it)."""
        mask = np.asarray(ts.action_mask).astype(np.int8)
        spec = self.world.action_spec

        def one(m: np.ndarray) -> Any:
            if not isinstance(spec, dict):
                return m
            return {k: m if isinstance(v, Discrete) else None for k, v in spec.items()}

        return {a: {"action_mask": one(mask[self._slot[a]])} for a in agents}

    def _obs(self, ts: Any, agents: list[str]) -> dict[str, np.ndarray]:
        obs = np.asarray(ts.obs).astype(self._obs_space.dtype)
        return {a: obs[self._slot[a]] for a in agents}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        seed = int(np.random.SeedSequence().entropy % 2**31) if seed is None else int(seed)
        self._key, k = jax.random.split(jax.random.PRNGKey(seed))
        self._state, self._ts = self._reset(k)
        active = np.asarray(self._ts.active)
        self.agents = [a for a in self.possible_agents if active[self._slot[a]]]
        return self._obs(self._ts, self.agents), self._infos(self._ts, self.agents)

    def _actions(self, actions: dict[str, Any]) -> Any:
        """The world's action tree for every slot: the given ones, the first legal action for the others."""
        first = np.argmax(np.asarray(self._ts.action_mask), -1).astype(np.int32)
        spec, n = self.world.action_spec, self.world.n_max

        def leaf(s: Discrete | Box, key: str | None) -> np.ndarray:
            if isinstance(s, Discrete):
                out = first.copy()
            else:
                out = np.zeros((n, *s.shape), np.float32)
            for a, v in actions.items():
                if a not in self._slot:
                    raise ValueError(f"unknown agent {a!r}; the agents are {self.possible_agents}")
                out[self._slot[a]] = v if key is None else v[key]
            return out

        return {k: leaf(s, k) for k, s in spec.items()} if isinstance(spec, dict) else leaf(spec, None)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if self._ts is None:
            raise RuntimeError("call reset() before step()")
        acting = list(self.agents)
        self._key, k = jax.random.split(self._key)
        self._state, self._ts = self._step(k, self._state, self._actions(actions))
        ts = self._ts
        reward, active = np.asarray(ts.reward), np.asarray(ts.active)
        over, cut = bool(ts.terminated), bool(ts.truncated)
        rewards = {a: float(reward[self._slot[a]]) for a in acting}
        terminations = {a: over or not active[self._slot[a]] for a in acting}
        truncations = {a: cut and not terminations[a] for a in acting}
        obs = self._obs(ts, acting)
        self.agents = [] if over or cut else [a for a in acting if active[self._slot[a]]]
        return obs, rewards, terminations, truncations, self._infos(ts, acting)

    def state(self) -> np.ndarray:
        if self._ts is None or self._ts.state is None:
            raise NotImplementedError(f"{self.world.name} has no global state (or reset() was not called)")
        return np.asarray(self._ts.state)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        from envs_jax.render import frame  # a grid world's picture, or the world's own draw(); else NotImplementedError

        return frame(self.world, self._state)

    def close(self) -> None:
        pass


def parallel_env(name: str, render_mode: str | None = None, agent_name: str = "agent",
                 **overrides: Any) -> ParallelWorld:
    """The registered world ``name`` (``envs_jax.make(name, **overrides)``) as a PettingZoo ``ParallelEnv``."""
    return ParallelWorld(make(name, **overrides), render_mode=render_mode, agent_name=agent_name)

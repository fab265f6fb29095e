"""Cooperative matrix games: tiny worlds with known optimal returns (for learning tests).

Both games are fully cooperative: every agent receives the same team reward. Every
agent observes the same vector, which is also the global ``state`` (for QMIX-style
mixers): the one-hot code of the current game state, all zeros once the game is over
(the terminal state). Agents stay active until the end; all actions are always legal.
Actions outside ``[0, num_actions)`` are clipped. There is no randomness: every episode
starts in the same state and the key changes nothing.

:class:`MatrixGame` (``"matrix"``): a one-shot game. ``n_agents`` agents each pick one
of ``A`` actions at once; every agent receives ``payoff[a_0][a_1]...`` and the episode
terminates. The payoff is a nested tuple of depth ``n_agents`` with every axis of the
same length ``A``; the default is the climbing game (Claus & Boutilier 1998),
``[[11, -30, 0], [-30, 7, 6], [0, 0, 5]]``, whose optimum (11) sits next to the
heaviest penalties. Observation: ``[1.0]`` before the move, ``[0.0]`` after
(``obs_channels`` ``("state_1",)``).

:class:`TwoStepGame` (``"two_step"``): the two-step game of the QMIX paper (Rashid et
al. 2018, Fig. 3), 2 agents with 2 actions. Step 1 (state ``1``): agent 0's action
chooses the next state, ``2A`` for action 0 and ``2B`` for action 1; agent 1's action
does nothing; no reward. Step 2: in ``2A`` every joint action pays ``payoff_2a``
(7 everywhere), in ``2B`` the payoff is ``payoff_2b[a_0][a_1]`` (``[[0, 1], [1, 8]]``);
then the episode terminates. Observation and state: one-hot over ``(1, 2A, 2B)``
(``obs_channels`` ``("state_1", "state_2A", "state_2B")``).
The optimum is 8 (agent 0 picks 2B, then both pick action 1); a value factorisation
that cannot condition on the state (VDN, IQL) typically settles for 7.

Both games accept ``max_steps`` (a time limit, truncating) for uniformity with the other
worlds; it has no effect unless it is shorter than the game. The agent count is fixed
(``agent_range`` ``(n, n)``); there are no positions. ``optimal_return(state)`` is the
largest payoff still reachable from ``state`` in the steps left (0 once over).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Env, Step, View, build_config, check_int


def payoff_table(field: str, value: Any, ndim: int | None = None) -> np.ndarray:
    """Validate a payoff given as nested tuples of numbers: a float32 array with equal axes."""
    try:
        table = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{field} must be nested tuples of numbers with equal lengths, got {value!r}") from e
    if table.ndim == 0 or table.size == 0:
        raise ValueError(f"{field} must be a non-empty nested tuple of numbers, got {value!r}")
    if ndim is not None and table.ndim != ndim:
        raise ValueError(f"{field} must have one axis per agent ({ndim}), got {table.ndim}")
    if len(set(table.shape)) != 1:
        raise ValueError(f"{field} must give every agent the same number of actions, got shape {table.shape}")
    if not np.isfinite(table).all():
        raise ValueError(f"{field} must be finite, got {value!r}")
    return table.astype(np.float32)


@struct.dataclass
class GameState:
    t: Array  # [] int32: steps taken
    node: Array  # [] int32: current game state (index into the one-hot code; -1 once over)


class _Game(Env):
    """Shared machinery: one-hot observations of ``state.node``, team rewards, time limit."""

    obs_dtype = jnp.float32
    obs_scale = 1.0
    random_start = False
    n_nodes: int
    obs_channels: tuple[str, ...]  # one name per game state of the one-hot code
    horizon: int  # steps until the game terminates
    max_steps: int

    def init_state(self, key: Array) -> GameState:
        return GameState(t=jnp.zeros((), jnp.int32), node=jnp.zeros((), jnp.int32))

    def observe(self, state: GameState) -> View:
        code = (jnp.arange(self.n_nodes) == state.node).astype(jnp.float32)
        obs = jnp.broadcast_to(code, (self.n_max, self.n_nodes))
        return View(obs=obs, active=jnp.ones(self.n_max, bool),
                    action_mask=jnp.ones((self.n_max, self.num_actions), bool), state=code)

    def _step(self, state: GameState, node: Array, reward: Array) -> tuple[GameState, Step]:
        over = state.node < 0  # stepping a finished game changes nothing and pays nothing
        t = state.t + 1
        terminated = over | (t >= self.horizon)
        node = jnp.where(terminated, -1, node).astype(jnp.int32)
        reward = jnp.where(over, 0.0, reward)
        step = Step(reward=jnp.full(self.n_max, reward, jnp.float32), terminated=terminated,
                    truncated=(t >= self.max_steps) & ~terminated, info={})
        return GameState(t=t, node=node), step


@dataclass(frozen=True)
class MatrixConfig:
    """Parameters of the one-shot matrix game; the default is the climbing game."""

    payoff: tuple = ((11.0, -30.0, 0.0), (-30.0, 7.0, 6.0), (0.0, 0.0, 5.0))
    n_agents: int = 2
    max_steps: int = 1


class MatrixGame(_Game):
    """A one-shot cooperative matrix game: every agent gets ``payoff[a_0][a_1]...``."""

    name = "matrix"
    n_nodes = 1
    obs_channels = ("state_1",)
    horizon = 1

    def __init__(self, **overrides):
        cfg = build_config(MatrixConfig, overrides, "matrix")
        n = check_int("n_agents", cfg.n_agents, 1)
        self.max_steps = check_int("max_steps", cfg.max_steps, 1)
        self.payoff = payoff_table("payoff", cfg.payoff, n)
        self.cfg = cfg
        self.n_max = n
        self.agent_range = (n, n)
        self.num_actions = self.payoff.shape[0]
        self.obs_shape = (1,)
        self.state_shape = (1,)

    def optimal_return(self, state: GameState) -> Array:
        """The largest payoff while the move is still to be made (and allowed), else 0."""
        playing = (state.node == 0) & (state.t < self.max_steps)
        return jnp.where(playing, float(self.payoff.max()), 0.0).astype(jnp.float32)

    def transition(self, key: Array, state: GameState, actions: Array) -> tuple[GameState, Step]:
        a = jnp.clip(actions.astype(jnp.int32), 0, self.num_actions - 1)
        reward = jnp.asarray(self.payoff)[tuple(a)]
        return self._step(state, state.node, reward)


@dataclass(frozen=True)
class TwoStepConfig:
    """Parameters of the QMIX paper's two-step game (its payoffs are the defaults)."""

    payoff_2a: tuple = ((7.0, 7.0), (7.0, 7.0))
    payoff_2b: tuple = ((0.0, 1.0), (1.0, 8.0))
    max_steps: int = 2


class TwoStepGame(_Game):
    """The two-step game: agent 0 picks ``2A`` or ``2B``, then both play that state's matrix."""

    name = "two_step"
    n_max = 2
    agent_range = (2, 2)
    num_actions = 2
    obs_shape = (3,)
    state_shape = (3,)
    n_nodes = 3
    obs_channels = ("state_1", "state_2A", "state_2B")
    horizon = 2

    def __init__(self, **overrides):
        cfg = build_config(TwoStepConfig, overrides, "two_step")
        self.max_steps = check_int("max_steps", cfg.max_steps, 1)
        tables = [payoff_table(f, getattr(cfg, f), 2) for f in ("payoff_2a", "payoff_2b")]
        for f, table in zip(("payoff_2a", "payoff_2b"), tables, strict=True):
            if table.shape != (2, 2):
                raise ValueError(f"{f} must be 2x2 (2 agents, 2 actions), got shape {table.shape}")
        self.cfg = cfg
        self.payoff = np.stack(tables)  # [2A/2B, a0, a1]

    def optimal_return(self, state: GameState) -> Array:
        """The largest second-step payoff reachable from ``state`` in the steps left (the first step pays nothing).

        In state 1 with two steps left: the best payoff of ``2A`` and ``2B``; in ``2A``/``2B``
        with a step left: that state's best payoff; otherwise 0.
        """
        left = self.max_steps - state.t
        best = jnp.asarray(self.payoff.reshape(2, -1).max(-1))  # [2A, 2B]
        later = jnp.where(state.node == 0, best.max() * (left >= 2), best[jnp.clip(state.node - 1, 0, 1)])
        return jnp.where((state.node >= 0) & (left >= 1), later, 0.0).astype(jnp.float32)

    def transition(self, key: Array, state: GameState, actions: Array) -> tuple[GameState, Step]:
        a = jnp.clip(actions.astype(jnp.int32), 0, 1)
        first = state.node == 0
        node = jnp.where(first, 1 + a[0], state.node)  # 2A is node 1, 2B node 2
        reward = jnp.where(first, 0.0, jnp.asarray(self.payoff)[jnp.clip(state.node - 1, 0, 1), a[0], a[1]])
        return self._step(state, node, reward)

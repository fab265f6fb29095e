"""Signal: one agent sees a bit, everyone must say it (communication required, known optimum).

``n_agents`` agents (drawn per episode from the range, default 2-4, ``n_max`` 4) stand at
random positions in the unit square. Each episode draws a bit ``b`` and one active agent,
the speaker, who is the only one to see it. Rules:

* every active agent picks ``0`` or ``1`` and receives ``1`` if it picked ``b``, else ``0``;
  then a new bit and a new speaker are drawn;
* episodes never terminate: they are truncated after ``max_steps`` (1) rounds.

Observation (float32, per agent): ``(is speaker, b if speaker else 0, 1)``, zero for
inactive slots (``obs_channels`` ``is_speaker, bit, one``); no global state; positions in
``TimeStep.pos``, in units of the square's side (``pos_extent`` 1). Inactive slots can
only pick ``0`` (their action is ignored).

Known optima, per-agent mean return per round: ``1`` for agents that communicate (the
speaker's encoding reaches the others; :meth:`Signal.optimal_return`, over the rounds
left); ``(1 + (n - 1) / 2) / n`` for independent agents, which can do no better than
chance on a bit they cannot see (:meth:`Signal.independent_return`, also over the rounds left).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, Env, Step, View, agent_range, build_config, check_int, draw_count


@dataclass(frozen=True)
class SignalConfig:
    """Parameters of the signal world."""

    n_agents: int | tuple[int, int] = (2, 4)
    n_max: int = 4
    max_steps: int = 1


@struct.dataclass
class SignalState:
    bit: Array  # [] int32
    speaker: Array  # [] int32 slot
    pos: Array  # [n_max, 2] float32
    active: Array  # [n_max] bool
    t: Array  # [] int32


class Signal(Env):
    """Only the speaker sees the bit; every agent is paid for naming it."""

    name = "signal"
    small = {"n_agents": (1, 2), "n_max": 3}
    ends_early = False
    obs_dtype = jnp.float32
    obs_scale = 1.0
    obs_channels = ("is_speaker", "bit", "one")
    pos_extent = 1.0

    def __init__(self, **overrides):
        cfg = build_config(SignalConfig, overrides, "signal")
        check_int("n_max", cfg.n_max, 1)
        check_int("max_steps", cfg.max_steps, 1)
        self.agent_range = agent_range("n_agents", cfg.n_agents, cfg.n_max)
        self.cfg = cfg
        self.n_max = cfg.n_max
        self.num_actions = 2
        self.obs_shape = (3,)
        self.max_steps = cfg.max_steps

    def init_state(self, key: Array) -> SignalState:
        k_n, k_round, k_pos = jax.random.split(key, 3)
        n = draw_count(k_n, *self.agent_range)
        active = jnp.arange(self.n_max) < n
        pos = jnp.where(active[:, None], jax.random.uniform(k_pos, (self.n_max, 2)), 0.0)
        bit, speaker = self._draw(k_round, n)
        return SignalState(bit=bit, speaker=speaker, pos=pos, active=active, t=jnp.zeros((), jnp.int32))

    @staticmethod
    def _draw(key: Array, n: Array) -> tuple[Array, Array]:
        k_bit, k_speaker = jax.random.split(key)
        return jax.random.randint(k_bit, (), 0, 2), jax.random.randint(k_speaker, (), 0, n)

    def transition(self, key: Array, state: SignalState, actions: Array) -> tuple[SignalState, Step]:
        reward = jnp.where(state.active & (actions == state.bit), 1.0, 0.0).astype(jnp.float32)
        t = state.t + 1
        out = Step(reward=reward, terminated=jnp.asarray(False), truncated=t >= self.cfg.max_steps, info={})
        bit, speaker = self._draw(key, state.active.sum())
        return state.replace(bit=bit, speaker=speaker, t=t), out

    def observe(self, state: SignalState) -> View:
        speaker = jnp.arange(self.n_max) == state.speaker
        obs = jnp.stack([speaker, speaker & (state.bit == 1), jnp.ones(self.n_max, bool)], -1)
        obs = jnp.where(state.active[:, None], obs, False).astype(jnp.float32)
        mask = jnp.stack([jnp.ones(self.n_max, bool), state.active], -1)
        return View(obs=obs, active=state.active, action_mask=mask, pos=state.pos)

    def optimal_return(self, state: SignalState) -> Array:
        """Best per-agent mean return from ``state`` on, for agents that communicate: 1 per round left."""
        return (self.cfg.max_steps - state.t).astype(jnp.float32)

    def independent_return(self, state: SignalState) -> Array:
        """Best per-agent mean return from ``state`` on for agents that cannot communicate:
        ``(1 + (n - 1) / 2) / n`` per round left."""
        n = state.active.sum().astype(jnp.float32)
        return (1.0 + (n - 1.0) / 2.0) / n * (self.cfg.max_steps - state.t)

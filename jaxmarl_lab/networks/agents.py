"""Agent Q-networks: parameter-shared (with agent ids), per-agent, and the centralised manager.

All take observations ``[..., n_agents, *obs_shape]`` (already float) and return
Q-values ``[..., n_agents, num_actions]``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxmarl_lab.networks.init import orthogonal
from jaxmarl_lab.networks.torsos import make_torso, one_hot_ids


class AgentQ(nn.Module):
    """One network for every agent; a one-hot agent id joins the features when ``agent_id``."""

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, obs):
        h = make_torso(self.torso, self.hidden, self.obs_shape)(obs)
        if self.agent_id:
            n = obs.shape[-1 - len(self.obs_shape)]
            h = jnp.concatenate([h, one_hot_ids(n, h.shape[:-2])], -1)
            h = nn.relu(nn.Dense(self.hidden)(h))
        return nn.Dense(self.num_actions)(h)


class _Single(nn.Module):
    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str
    hidden: int

    @nn.compact
    def __call__(self, obs):
        return nn.Dense(self.num_actions)(make_torso(self.torso, self.hidden, self.obs_shape)(obs))


class PerAgentQ(nn.Module):
    """An independent network (own parameters) per agent slot."""

    num_actions: int
    obs_shape: tuple[int, ...]
    n_agents: int
    torso: str = "auto"
    hidden: int = 64

    @nn.compact
    def __call__(self, obs):
        axis = obs.ndim - 1 - len(self.obs_shape)
        net = nn.vmap(_Single, variable_axes={"params": 0}, split_rngs={"params": True},
                      in_axes=axis, out_axes=axis, axis_size=self.n_agents)
        return net(self.num_actions, self.obs_shape, self.torso, self.hidden)(obs)


class ManagerQ(nn.Module):
    """The takeout paper's centralised manager: one network sees every agent's view.

    Each agent's observation goes through a shared encoder; the encodings of all
    slots (zero for inactive ones) are concatenated and fully connected layers output
    the Q-values of every agent. Call with ``(obs, active)``.
    """

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64

    @nn.compact
    def __call__(self, obs, active):
        h = make_torso(self.torso, self.hidden, self.obs_shape)(obs) * active[..., None]
        n = h.shape[-2]
        joint = h.reshape(*h.shape[:-2], -1)
        joint = nn.relu(nn.Dense(self.hidden * 2)(joint))
        q = nn.Dense(n * self.num_actions)(joint)
        return q.reshape(*q.shape[:-1], n, self.num_actions)


class RecurrentQ(nn.Module):
    """Parameter-shared recurrent agent: torso -> GRU/LSTM cell -> Q-values, one step per call.

    ``__call__(carry, obs, first) -> (carry, q)``: the carry of slots whose observation is
    the first of an episode (``first [...]``, broadcast over agents) is reset to zeros
    before the step. ``initial_carry(lead)`` gives the zero carry ``[*lead, hidden]``.
    """

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True
    cell: str = "gru"

    def initial_carry(self, lead: tuple[int, ...]):
        z = jnp.zeros((*lead, self.hidden), jnp.float32)
        return (z, z) if self.cell == "lstm" else z

    @nn.compact
    def __call__(self, carry, obs, first):
        h = make_torso(self.torso, self.hidden, self.obs_shape)(obs)
        if self.agent_id:
            n = obs.shape[-1 - len(self.obs_shape)]
            h = jnp.concatenate([h, one_hot_ids(n, h.shape[:-2])], -1)
        reset = first[..., None, None]
        carry = jax.tree.map(lambda c: jnp.where(reset, 0.0, c), carry)
        kind = nn.OptimizedLSTMCell if self.cell == "lstm" else nn.GRUCell
        cell = kind(self.hidden, recurrent_kernel_init=orthogonal())
        carry, y = cell(carry, h)
        return carry, nn.Dense(self.num_actions)(y)

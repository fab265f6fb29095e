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

INITS = ("lecun", "orthogonal")  # the shared agents' dense kernels: flax's lecun_normal, or orthogonal(1.0)
ID_AT = ("features", "obs")  # where the shared agents' one-hot id joins: the torso's output, or the observation


def _dense_init(kernels: str):
    if kernels not in INITS:
        raise ValueError(f"kernels must be one of {INITS}, got {kernels!r}")
    return None if kernels == "lecun" else orthogonal(1.0)


def _dense(features: int, kernel_init):
    return nn.Dense(features) if kernel_init is None else nn.Dense(features, kernel_init=kernel_init)


def _shared_features(module, obs, kernel_init):
    """The torso's features of ``obs [..., n, *obs_shape]``, with the one-hot agent ids where ``agent_id``:
    joined to the flattened observation (``id_at="obs"``, MLP torso) or to the torso's output."""
    n = obs.shape[-1 - len(module.obs_shape)]
    if not module.agent_id:
        return make_torso(module.torso, module.hidden, module.obs_shape, module.mlp_layers, kernel_init)(obs)
    if module.id_at not in ID_AT:
        raise ValueError(f"id_at must be one of {ID_AT}, got {module.id_at!r}")
    if module.id_at == "obs":
        x = obs.reshape(*obs.shape[: obs.ndim - len(module.obs_shape)], -1)
        x = jnp.concatenate([x, one_hot_ids(n, x.shape[:-2])], -1)
        return make_torso("mlp", module.hidden, (x.shape[-1],), module.mlp_layers, kernel_init)(x)
    h = make_torso(module.torso, module.hidden, module.obs_shape, module.mlp_layers, kernel_init)(obs)
    return jnp.concatenate([h, one_hot_ids(n, h.shape[:-2])], -1)


class AgentQ(nn.Module):
    """One network for every agent; a one-hot agent id joins the features (then a ReLU dense layer) when
    ``agent_id``, or the observation (``id_at="obs"``, MLP torso). ``kernels``: the dense layers' initialiser."""

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True
    mlp_layers: int = 2
    kernels: str = "lecun"
    id_at: str = "features"

    @nn.compact
    def __call__(self, obs):
        k = _dense_init(self.kernels)
        h = _shared_features(self, obs, k)
        if self.agent_id and self.id_at == "features":
            h = nn.relu(_dense(self.hidden, k)(h))
        return _dense(self.num_actions, k)(h)


class _Single(nn.Module):
    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str
    hidden: int
    mlp_layers: int = 2

    @nn.compact
    def __call__(self, obs):
        return nn.Dense(self.num_actions)(make_torso(self.torso, self.hidden, self.obs_shape, self.mlp_layers)(obs))


class PerAgentQ(nn.Module):
    """An independent network (own parameters) per agent slot."""

    num_actions: int
    obs_shape: tuple[int, ...]
    n_agents: int
    torso: str = "auto"
    hidden: int = 64
    mlp_layers: int = 2

    @nn.compact
    def __call__(self, obs):
        axis = obs.ndim - 1 - len(self.obs_shape)
        net = nn.vmap(_Single, variable_axes={"params": 0}, split_rngs={"params": True},
                      in_axes=axis, out_axes=axis, axis_size=self.n_agents)
        return net(self.num_actions, self.obs_shape, self.torso, self.hidden, self.mlp_layers)(obs)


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
    mlp_layers: int = 2

    @nn.compact
    def __call__(self, obs, active):
        h = make_torso(self.torso, self.hidden, self.obs_shape, self.mlp_layers)(obs) * active[..., None]
        n = h.shape[-2]
        joint = h.reshape(*h.shape[:-2], -1)
        joint = nn.relu(nn.Dense(self.hidden * 2)(joint))
        q = nn.Dense(n * self.num_actions)(joint)
        return q.reshape(*q.shape[:-1], n, self.num_actions)


class RecurrentQ(nn.Module):
    """Parameter-shared recurrent agent: torso -> GRU/LSTM cell -> Q-values, one step per call (agent ids,
    ``id_at`` and ``kernels`` as :class:`AgentQ`'s).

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
    mlp_layers: int = 2
    kernels: str = "lecun"  # the torso's and Q head's (the cell keeps its own initialisers)
    id_at: str = "features"

    def initial_carry(self, lead: tuple[int, ...]):
        z = jnp.zeros((*lead, self.hidden), jnp.float32)
        return (z, z) if self.cell == "lstm" else z

    @nn.compact
    def __call__(self, carry, obs, first):
        k = _dense_init(self.kernels)
        h = _shared_features(self, obs, k)
        reset = first[..., None, None]
        carry = jax.tree.map(lambda c: jnp.where(reset, 0.0, c), carry)
        kind = nn.OptimizedLSTMCell if self.cell == "lstm" else nn.GRUCell
        cell = kind(self.hidden, recurrent_kernel_init=orthogonal())
        carry, y = cell(carry, h)
        return carry, _dense(self.num_actions, k)(y)

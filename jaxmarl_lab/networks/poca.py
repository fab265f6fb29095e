"""MA-POCA's centralised critic (Cohen et al. 2021, ml-agents' ``POCAValueNetwork``): one network that gives
the group's value ``V(o_1..o_k)`` over the active agents and every agent's counterfactual baseline
``b_i(o_i, {(o_j, a_j)}_{j != i})``.

Both pass entities through the same body: an observation encoder shared by every entity, a linear entity
embedding (``obs_embed`` for an observation alone, ``obs_action_embed`` for an observation with its action),
:class:`ResidualSelfAttention` masked to the active entities and mean-pooled over them, a dense body, the
count feature ``2 k / n_max - 1`` (``k`` entities) and one linear value head. The value sees every active
agent's observation; agent ``i``'s baseline sees its own observation alone and the other active agents'
observations with their actions, so it is a value of ``i``'s situation that does not depend on ``i``'s action.
Inactive slots (dead, or not in the episode) are masked out of the attention and the pooling: they change
nothing. The attention and embedding kernels start from ``N(0, 0.125 / embed)`` (ml-agents' T-Fixup gain).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.core import ActionSpec, Box, Discrete

Array = jax.Array


def action_features(spec: ActionSpec, action: Any) -> Array:
    """The actions ``[..., n]`` of ``spec`` as flat float features ``[..., n, D]``: one-hot for a ``Discrete``
    leaf, the value clipped to its bounds for a ``Box`` leaf, joined in the spec's (sorted-key) order."""

    def one(leaf: Discrete | Box, a: Array) -> Array:
        if isinstance(leaf, Discrete):
            return jax.nn.one_hot(a, leaf.n, dtype=jnp.float32)
        a = jnp.clip(a, leaf.low, leaf.high).astype(jnp.float32)
        return a.reshape(*a.shape[: a.ndim - len(leaf.shape)], -1)

    return jnp.concatenate(jax.tree.leaves(jax.tree.map(one, spec, action)), -1)


def masked_pool(x: Array, mask: Array) -> Array:
    """The mean of ``x [..., N, E]`` over the entities where ``mask [..., N]`` holds (0 where none does)."""
    m = mask[..., None].astype(x.dtype)
    return (x * m).sum(-2) / jnp.maximum(m.sum(-2), 1.0)


class ResidualSelfAttention(nn.Module):
    """ml-agents' residual self-attention: LayerNorm, multi-head attention over the entities where ``mask``
    holds, a linear output plus the residual, LayerNorm, then the masked mean over the entities:
    ``[..., N, E]`` -> ``[..., E]``."""

    embed: int
    heads: int = 4

    @nn.compact
    def __call__(self, x: Array, mask: Array) -> Array:
        init = nn.initializers.normal(np.sqrt(0.125 / self.embed))
        h = nn.LayerNorm()(x)
        attn = nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.embed, out_features=self.embed,
                                               kernel_init=init)
        out = nn.Dense(self.embed, kernel_init=init)(attn(h, h, mask=mask[..., None, None, :])) + h
        return masked_pool(nn.LayerNorm()(out), mask)


class POCACritic(nn.Module):
    """The value and the baselines of MA-POCA (module docstring); inputs are flat float observations
    ``[..., n, F]``, action features ``[..., n, D]`` (:func:`action_features`) and ``active [..., n]``."""

    hidden: int = 64
    embed: int = 64
    heads: int = 4

    def setup(self) -> None:
        init = nn.initializers.normal(np.sqrt(0.125 / self.embed))
        self.encoder = nn.Dense(self.hidden)
        self.obs_embed = nn.Dense(self.embed, kernel_init=init)
        self.obs_action_embed = nn.Dense(self.embed, kernel_init=init)
        self.attention = ResidualSelfAttention(self.embed, self.heads)
        self.body = [nn.Dense(self.hidden), nn.Dense(self.hidden)]
        self.head = nn.Dense(1)

    def _encode(self, obs: Array) -> Array:
        return nn.relu(self.encoder(obs))

    def _out(self, entities: Array, mask: Array, n_max: int) -> Array:
        h = self.attention(entities, mask)
        for layer in self.body:
            h = nn.relu(layer(h))
        count = 2.0 * mask.sum(-1, keepdims=True).astype(jnp.float32) / n_max - 1.0
        return self.head(jnp.concatenate([h, count], -1))[..., 0]

    def value(self, obs: Array, active: Array) -> Array:
        """The group's value ``[...]`` from every active agent's observation."""
        return self._out(self.obs_embed(self._encode(obs)), active, obs.shape[-2])

    def baseline(self, obs: Array, actions: Array, active: Array) -> Array:
        """Every agent's counterfactual baseline ``[..., n]``: its own observation, the others' observations
        with their actions (entity ``j`` of agent ``i``'s set is ``j``'s observation alone when ``j == i``)."""
        n = obs.shape[-2]
        enc = self._encode(obs)
        own = self.obs_embed(enc)  # [..., n, E]
        other = self.obs_action_embed(jnp.concatenate([enc, actions], -1))
        eye = jnp.eye(n, dtype=bool)[..., None]  # [i, j, 1]
        entities = jnp.where(eye, own[..., None, :, :], other[..., None, :, :])  # [..., i, j, E]
        mask = jnp.broadcast_to(active[..., None, :], (*active.shape, n))  # [..., i, j]: j is active
        return self._out(entities, mask, n)

    def __call__(self, obs: Array, actions: Array, active: Array) -> tuple[Array, Array]:
        return self.value(obs, active), self.baseline(obs, actions, active)

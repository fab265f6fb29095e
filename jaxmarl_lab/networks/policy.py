"""Actor and critic networks of the policy-gradient learners (parameter-shared over agents)."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from jaxmarl_lab.networks.torsos import make_torso, one_hot_ids


def _ortho(scale: float):
    return nn.initializers.orthogonal(scale)


class Actor(nn.Module):
    """Per-agent policy logits ``[..., n, A]`` from observations ``[..., n, *obs_shape]``."""

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, obs):
        h = make_torso(self.torso, self.hidden, self.obs_shape)(obs)
        if self.agent_id:
            h = jnp.concatenate([h, one_hot_ids(h.shape[-2], h.shape[:-2])], -1)
            h = nn.tanh(nn.Dense(self.hidden, kernel_init=_ortho(np.sqrt(2)))(h))
        return nn.Dense(self.num_actions, kernel_init=_ortho(0.01))(h)


class Critic(nn.Module):
    """Per-agent values ``[..., n]`` from per-agent inputs ``[..., n, *in_shape]`` (obs, or state + obs)."""

    in_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, x):
        h = make_torso(self.torso, self.hidden, self.in_shape)(x)
        if self.agent_id:
            h = jnp.concatenate([h, one_hot_ids(h.shape[-2], h.shape[:-2])], -1)
            h = nn.tanh(nn.Dense(self.hidden, kernel_init=_ortho(np.sqrt(2)))(h))
        return nn.Dense(1, kernel_init=_ortho(1.0))(h)[..., 0]

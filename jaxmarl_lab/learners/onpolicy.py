"""Pieces shared by the on-policy learners: GAE, reward mixing, masked statistics."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(reward, value, next_value, terminal, cut, gamma: float, lam: float):
    """Generalised advantage estimation over a time-major rollout ``[T, ...]``.

    ``next_value[t]`` is the value of step ``t``'s own next observation (the true last
    observation when an episode is truncated); ``terminal[t]`` stops bootstrapping
    (the episode terminated or the agent left); ``cut[t]`` stops the recursion (any
    episode end, truncation included, or the agent left). Returns ``(advantages,
    returns)`` with ``returns = advantages + value``.
    """
    delta = reward + gamma * next_value * (1.0 - terminal) - value

    def back(acc, x):
        d, c = x
        acc = d + gamma * lam * (1.0 - c) * acc
        return acc, acc

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, cut), reverse=True)
    return adv, adv + value


def mix_rewards(reward, active, alpha: float):
    """Each agent's reward as ``alpha * own + (1 - alpha) * mean over active agents`` (``[..., n]``)."""
    a = active.astype(jnp.float32)
    team = (reward * a).sum(-1, keepdims=True) / jnp.maximum(a.sum(-1, keepdims=True), 1.0)
    return (alpha * reward + (1.0 - alpha) * team) * a


def masked_mean(x, mask):
    m = mask.astype(jnp.float32)
    return (x * m).sum() / jnp.maximum(m.sum(), 1.0)


def masked_normalise(x, mask, eps: float = 1e-8):
    """Standardise ``x`` over the entries where ``mask`` holds (others come out as zero)."""
    mu = masked_mean(x, mask)
    var = masked_mean((x - mu) ** 2, mask)
    return jnp.where(mask, (x - mu) / jnp.sqrt(var + eps), 0.0)

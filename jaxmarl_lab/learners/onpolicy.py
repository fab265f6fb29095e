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


def td_lambda_targets(reward, next_value, terminal, cut, gamma: float, lam: float):
    """TD(lambda) targets over a time-major rollout ``[T, ...]`` (pymarl's ``build_td_lambda_targets``).

    ``G_t = r_t + gamma (1 - terminal_t) [(1 - lam) next_value_t + lam G'_{t+1}]`` with
    ``G'_{t+1} = next_value_t`` where ``cut_t`` (any episode end, or the agent left) or at
    the last step of the rollout, else ``G_{t+1}``. ``next_value[t]`` is the (target)
    value of step ``t``'s own next step: the taken action's value at ``t + 1`` inside an
    episode, the value of the true last observation when an episode is truncated or the
    rollout ends there; ``terminal[t]`` stops bootstrapping (termination, or the agent
    left). Masks may be bool or float.
    """
    terminal = jnp.asarray(terminal, jnp.float32)
    cut = jnp.asarray(cut, jnp.float32)

    def back(g_next, x):
        r, nv, term, c = x
        g_next = c * nv + (1.0 - c) * g_next
        g = r + gamma * (1.0 - term) * ((1.0 - lam) * nv + lam * g_next)
        return g, g

    _, ret = jax.lax.scan(back, next_value[-1], (reward, next_value, terminal, cut), reverse=True)
    return ret

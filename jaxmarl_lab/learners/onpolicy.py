"""Pieces shared by the on-policy learners: GAE, reward mixing, masked statistics.

Masked running normalisation (:class:`RunningStats`): a pure running mean and variance
per feature, merged batch by batch with Chan et al.'s count-weighted parallel formula, whose
updates take a ``mask`` so inactive agent slots (padding, agents that left) never enter the
statistics::

    st = running_stats(obs_shape)              # empty: mean 0, var 1, count 0 (normalising is the identity)
    st = update_stats(st, x, active)           # x [..., *feat], active [...]: only active rows count
    y = normalise(st, x)                       # (x - mean) / sqrt(var + eps), clipped to +-clip
    x = denormalise(st, y)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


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


def agent_ends(active, final_active, terminated, done):
    """``(terminal, cut)`` ``[..., n]`` of a rollout's steps: an agent's bootstrapping stops where the episode
    terminated or its part of it ended (active, then not); its recursion is cut at any episode end
    (truncation included) or where it left. ``terminated`` and ``done`` are per env ``[...]``."""
    left = active & ~final_active
    return terminated[..., None] | left, done[..., None] | left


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


# ----------------------------------------------------------------------------- masked running normalisation
@struct.dataclass
class RunningStats:
    """Running per-feature mean and (population) variance of everything seen so far, and its count."""

    mean: jax.Array  # [*feat]
    var: jax.Array  # [*feat]
    count: jax.Array  # [] float32, the number of (active) rows merged in


def running_stats(shape: tuple[int, ...] = ()) -> RunningStats:
    """Empty statistics of features of ``shape``: mean 0, var 1 (so :func:`normalise` is the identity), count 0."""
    return RunningStats(mean=jnp.zeros(shape, jnp.float32), var=jnp.ones(shape, jnp.float32),
                        count=jnp.zeros((), jnp.float32))


def batch_stats(x, mask) -> RunningStats:
    """Mean and variance over the rows of ``x [..., *feat]`` where ``mask [...]`` holds (the leading
    ``mask.ndim`` axes are rows); count 0 (mean 0, var 1) when none does."""
    x = jnp.asarray(x, jnp.float32)
    m = jnp.asarray(mask, jnp.float32).reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    axes = tuple(range(mask.ndim))
    count = m.sum()
    n = jnp.maximum(count, 1.0)
    mean = (x * m).sum(axes) / n
    var = (((x - mean) ** 2) * m).sum(axes) / n
    empty = count == 0
    return RunningStats(mean=jnp.where(empty, 0.0, mean), var=jnp.where(empty, 1.0, var), count=count)


def merge_stats(a: RunningStats, b: RunningStats) -> RunningStats:
    """The statistics of the union of two sets of rows (Chan et al.'s parallel update, count-weighted);
    ``a`` unchanged when ``b`` is empty."""
    total = a.count + b.count
    safe = jnp.maximum(total, 1e-12)
    delta = b.mean - a.mean
    mean = a.mean + delta * (b.count / safe)
    m2 = a.var * a.count + b.var * b.count + delta**2 * (a.count * b.count / safe)
    keep = b.count == 0
    return RunningStats(mean=jnp.where(keep, a.mean, mean), var=jnp.where(keep, a.var, m2 / safe), count=total)


def update_stats(stats: RunningStats, x, mask) -> RunningStats:
    """``stats`` with the rows of ``x [..., *feat]`` where ``mask [...]`` holds merged in."""
    return merge_stats(stats, batch_stats(x, mask))


def normalise(stats: RunningStats, x, clip: float | None = 10.0, eps: float = 1e-8):
    """``(x - mean) / sqrt(var + eps)``, clipped to ``[-clip, clip]`` (no clipping when ``clip`` is None)."""
    y = (jnp.asarray(x, jnp.float32) - stats.mean) / jnp.sqrt(stats.var + eps)
    return y if clip is None else jnp.clip(y, -clip, clip)


def denormalise(stats: RunningStats, y, eps: float = 1e-8):
    """The inverse of :func:`normalise` (without its clipping): ``y * sqrt(var + eps) + mean``."""
    return y * jnp.sqrt(stats.var + eps) + stats.mean

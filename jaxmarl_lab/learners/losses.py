"""The learners' losses as pure functions of arrays (the trainers compute the networks' outputs and call
these; brax's split of losses from orchestration). Every mean is over the active slots: a slot that did
not act contributes nothing.

* :func:`taken`, :func:`greedy_next`: the taken action's value, the (double-Q) bootstrap value;
* :func:`td_loss`: the masked squared TD error of the value learners (per agent or of a mixed value);
* :func:`ppo_loss`: the clipped surrogate, the (clipped) value loss and the entropy bonus;
* :func:`poca_loss`: MA-POCA's, the same with a group value and per-agent counterfactual baselines;
* :func:`bc_loss`: behaviour cloning's (ml-agents'), of a policy on demonstrated actions;
* :func:`counterfactual_advantage`, :func:`coma_actor_loss`: COMA's baseline and actor loss.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxmarl_lab.learners.onpolicy import masked_mean, masked_normalise
from jaxmarl_lab.networks.policy import NEG, Categorical, is_dist

__all__ = ["bc_loss", "clipped_surrogate", "coma_actor_loss", "counterfactual_advantage", "greedy_next", "poca_loss",
           "ppo_loss", "taken", "td_loss", "value_error"]


def taken(values: jax.Array, action: jax.Array) -> jax.Array:
    """``values [..., A]`` at the integer ``action [...]``."""
    return jnp.take_along_axis(values, action[..., None], -1)[..., 0]


def greedy_next(target_next: jax.Array, online_next: jax.Array | None, next_mask: jax.Array) -> jax.Array:
    """The target network's value ``[...]`` of the best legal next action, chosen by the online network
    (double Q) or, when ``online_next`` is None, by the target network itself; no gradient."""
    chooser = target_next if online_next is None else online_next
    best = jnp.argmax(jnp.where(next_mask, chooser, -jnp.inf), -1)
    return jax.lax.stop_gradient(taken(target_next, best))


def td_loss(target: jax.Array, value: jax.Array, weight: jax.Array) -> jax.Array:
    """``sum((target - value)^2 w^2) / max(sum w, 1)``: the weighted (0/1: masked) mean squared TD error."""
    return (((target - value) * weight) ** 2).sum() / jnp.maximum(weight.sum(), 1.0)


def clipped_surrogate(logp: jax.Array, old_logp: jax.Array, adv: jax.Array, clip: float) -> jax.Array:
    """PPO's per-sample policy loss ``-min(r A, clip(r, 1 - clip, 1 + clip) A)``, ``r`` the probability ratio."""
    ratio = jnp.exp(logp - old_logp)
    return -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip, 1 + clip) * adv)


def value_error(value: jax.Array, old_value: jax.Array, ret: jax.Array, clip: float | None) -> jax.Array:
    """The per-sample squared error ``(V - R)^2``; with ``clip`` the larger of it and the clipped one
    (``old_value + clip(V - old_value, -clip, clip)``)."""
    err = (value - ret) ** 2
    if clip is None:
        return err
    return jnp.maximum(err, (old_value + jnp.clip(value - old_value, -clip, clip) - ret) ** 2)


def ppo_loss(logp: jax.Array, ent: jax.Array, value: jax.Array, old_logp: jax.Array, old_value: jax.Array,
             adv: jax.Array, ret: jax.Array, active: jax.Array, *, clip: float, clip_value: bool, vf_coef: float,
             ent_coef: float) -> tuple[jax.Array, dict]:
    """PPO's loss over the active slots: ``-min(r A, clip(r) A) + vf_coef / 2 (V - R)^2 - ent_coef H``.

    ``logp``, ``ent`` and ``value`` are the current policy's and critic's, ``old_*`` the behaviour's;
    the advantages are standardised over the active slots; with ``clip_value`` the value loss is the
    larger of the plain and the clipped one (``old_value + clip(V - old_value)``).
    """
    pg = clipped_surrogate(logp, old_logp, masked_normalise(adv, active), clip)
    v_loss = value_error(value, old_value, ret, clip if clip_value else None)
    pg_l, v_l, ent_l = masked_mean(pg, active), 0.5 * masked_mean(v_loss, active), masked_mean(ent, active)
    total = pg_l + vf_coef * v_l - ent_coef * ent_l
    return total, {"policy_loss": pg_l, "value_loss": v_l, "entropy": ent_l}


def poca_loss(logp: jax.Array, ent: jax.Array, value: jax.Array, baseline: jax.Array, old_logp: jax.Array,
              old_value: jax.Array, old_baseline: jax.Array, adv: jax.Array, ret: jax.Array, active: jax.Array, *,
              clip: float, clip_value: bool, vf_coef: float, baseline_coef: float, ent_coef: float
              ) -> tuple[jax.Array, dict]:
    """MA-POCA's loss (ml-agents): ``policy + vf_coef (value + baseline_coef baseline) - ent_coef H``.

    Per agent ``[..., n]``: ``logp``, ``ent``, the ``baseline`` and its ``old_baseline``, the advantages
    ``adv`` (the group's lambda-return less the baseline, standardised over the active slots) and ``active``;
    per group ``[...]``: the ``value``, its ``old_value`` and the lambda-return ``ret``, which both the value
    (over the groups with an active agent) and every active agent's baseline regress on, each with a
    (clipped) half squared error.
    """
    vclip = clip if clip_value else None
    pg = clipped_surrogate(logp, old_logp, masked_normalise(adv, active), clip)
    v_l = 0.5 * masked_mean(value_error(value, old_value, ret, vclip), active.any(-1))
    b_l = 0.5 * masked_mean(value_error(baseline, old_baseline, ret[..., None], vclip), active)
    pg_l, ent_l = masked_mean(pg, active), masked_mean(ent, active)
    total = pg_l + vf_coef * (v_l + baseline_coef * b_l) - ent_coef * ent_l
    return total, {"policy_loss": pg_l, "value_loss": v_l, "baseline_loss": b_l, "entropy": ent_l}


def counterfactual_advantage(pi: jax.Array, q: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """COMA's ``(A, b)``: ``b = sum_a pi(a) Q(a)`` and ``A = Q(u) - b`` (``[..., n]``, stop-gradient)."""
    pi, q = jax.lax.stop_gradient(pi), jax.lax.stop_gradient(q)
    baseline = (pi * q).sum(-1)
    return taken(q, action) - baseline, baseline


def coma_actor_loss(logp_all: jax.Array, q: jax.Array, action: jax.Array, active: jax.Array,
                    ent_coef: float) -> tuple[jax.Array, dict]:
    """COMA's actor loss over the active slots: ``-mean(A log pi(u)) - ent_coef * mean(entropy)``.

    ``logp_all [..., n, A]`` are the policy's log-probabilities, ``q [..., n, A]`` the
    critic's ``Q_i(s, u^{-i}, .)``, ``action`` and ``active`` ``[..., n]``.
    """
    pi = jnp.exp(logp_all)
    adv, _ = counterfactual_advantage(pi, q, action)
    pg = masked_mean(-adv * taken(logp_all, action), active)
    ent = masked_mean(-(pi * logp_all).sum(-1), active)
    return pg - ent_coef * ent, {"policy_loss": pg, "entropy": ent,
                                 "advantage": masked_mean(jnp.abs(adv), active)}


def bc_loss(dists: Any, expert: Any, active: jax.Array, key: jax.Array) -> jax.Array:
    """Behaviour cloning's loss (ml-agents' ``BCModule``) over the active slots: per agent, the sum over the
    action leaves of ``-log pi(a*)`` for a categorical leaf (0 where the action mask forbids ``a*``) and the mean
    squared error between a (reparameterised) sample and ``a*`` for a Gaussian one; ``dists`` are the policy's,
    ``expert`` the demonstrated actions."""
    leaves = jax.tree.leaves(dists, is_leaf=is_dist)
    keys = jax.random.split(key, len(leaves))
    per_agent = 0.0
    for d, a, k in zip(leaves, jax.tree.leaves(expert), keys, strict=True):
        if isinstance(d, Categorical):  # a demonstrated action the mask forbids (the world ignored it) is left out
            legal = taken(d.logits, a) > NEG / 2
            per_agent = per_agent - jnp.where(legal, d.log_prob(a), 0.0)
        else:
            per_agent = per_agent + ((d.sample(k) - a) ** 2).mean(tuple(range(-d.log_std.ndim, 0)))
    return masked_mean(per_agent, active)

"""Pieces shared by the learner families: the clipped, sweepable optimiser, setting its hyperparameters,
the check of swept hyperparameters, and the protocol members written once (:class:`TrainerBase`)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from envs_jax.core import Env
from jaxmarl_lab.learners import evaluate

__all__ = ["TrainerBase", "check_hp", "clipped_optimizer", "finished_return", "global_state", "run_updates",
           "set_hyperparam"]


def clipped_optimizer(name: str, lr: float, max_grad_norm: float, *, rmsprop_decay: float,
                      rmsprop_eps: float = 1e-5) -> optax.GradientTransformation:
    """``chain(clip_by_global_norm(max_grad_norm), inject_hyperparams(adam | rmsprop | radam)(learning_rate=lr, ...))``.

    ``name`` is ``"adam"`` or ``"radam"`` (optax's defaults) or ``"rmsprop"`` (``decay=rmsprop_decay``,
    ``eps=rmsprop_eps``). The learning rate is a hyperparameter of the state, where a traced (swept) value
    can be put with :func:`set_hyperparam`.
    """
    if name == "adam":
        opt = optax.inject_hyperparams(optax.adam)(learning_rate=lr)
    elif name == "radam":
        opt = optax.inject_hyperparams(optax.radam)(learning_rate=lr)
    elif name == "rmsprop":
        opt = optax.inject_hyperparams(optax.rmsprop)(learning_rate=lr, decay=rmsprop_decay, eps=rmsprop_eps)
    else:
        raise ValueError(f"optimizer must be 'adam', 'rmsprop' or 'radam', got {name!r}")
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), opt)


def set_hyperparam(opt_state: Any, **values: Any) -> Any:
    """A copy of ``opt_state`` with the named injected hyperparameters (``optax.inject_hyperparams``) set,
    wherever they are in the optimiser chain: ``set_hyperparam(opt, learning_rate=lr)``."""
    try:
        return optax.tree_utils.tree_set(opt_state, **values)
    except KeyError:
        raise ValueError(f"the optimiser state has no hyperparameter(s) {sorted(values)} to set "
                         "(not built with optax.inject_hyperparams?)") from None


def check_hp(hp: dict | None, allowed: Iterable[str]) -> None:
    """Refuse (``ValueError``) swept hyperparameters a trainer does not trace."""
    allowed = tuple(allowed)
    unknown = sorted(set(hp or {}) - set(allowed))
    if unknown:
        names = allowed[0] if len(allowed) == 1 else f"{', '.join(allowed[:-1])} and {allowed[-1]}"
        raise ValueError(f"hyperparameter(s) {unknown} cannot be swept (traced): only {names} can")


def run_updates(trainer: Any, state: Any, length: int, report: Any = None) -> tuple[Any, dict]:
    """``length`` updates of one seed as one ``lax.scan``: ``(state, metrics [length])``.

    ``report(i)`` (a host callback) gets the 0-based index of every 1% of the updates once it is done;
    it reads only the (unbatched) update counter, so the numbers are those without it.
    """
    if report is None:
        return jax.lax.scan(lambda s, _: trainer.update(s), state, None, length)
    every = max(1, length // 100)

    def body(s: Any, i: jax.Array) -> tuple[Any, dict]:
        s, m = trainer.update(s)
        jax.lax.cond((i + 1) % every == 0, lambda: jax.debug.callback(report, i), lambda: None)
        return s, m

    return jax.lax.scan(body, state, jnp.arange(length))


class TrainerBase:
    """The members of the learner protocol (:class:`~jaxmarl_lab.learners.protocol.Trainer`) that every
    trainer shares: ``train`` on ``init``/``update`` and ``greedy_returns`` on ``act``/``initial_carry``.
    A subclass sets ``num_updates`` and ``base`` (the world it was built for)."""

    num_updates: int
    base: Env

    def train(self, key: jax.Array, hp: dict | None = None) -> tuple[Any, dict]:
        """The whole run of one seed as one scan: ``(final state, metrics [num_updates])``."""
        return run_updates(self, self.init(key, hp), self.num_updates)

    def greedy_returns(self, params: Any, key: jax.Array, episodes: int, env: Env | None = None) -> jax.Array:
        """Mean per-agent return ``[episodes]`` of greedy episodes (on ``env`` or the training world),
        see :func:`jaxmarl_lab.learners.evaluate.trainer_returns`."""
        return evaluate.trainer_returns(self, params, key, episodes, self.base if env is None else env)


def global_state(flat_obs: jax.Array, state: jax.Array | None, active: jax.Array, env: Env) -> jax.Array:
    """The centralised input ``[..., S]``: the world's global state flattened, or, for a world without one,
    the mean of the active agents' flat observations ``flat_obs [..., n, F]``."""
    if state is not None:
        ndim = len(getattr(env, "state_shape", state.shape[-1:]))
        return state.reshape(*state.shape[: state.ndim - ndim], -1).astype(jnp.float32)
    w = active[..., None].astype(jnp.float32)
    return (flat_obs * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)


def finished_return(done: jax.Array, ret: jax.Array, last: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean return of the episodes that ended in a rollout, how many ended)``; ``last`` when none did.

    ``done`` and ``ret`` are the rollout's per-step, per-env ``info["episode"]`` flags and mean returns."""
    n_done = done.sum()
    return jnp.where(n_done > 0, (ret * done).sum() / jnp.maximum(n_done, 1), last), n_done

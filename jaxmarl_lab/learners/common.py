"""Pieces shared by the learner families: the clipped, sweepable optimiser of the value learners and COMA."""

from __future__ import annotations

import optax

__all__ = ["clipped_optimizer"]


def clipped_optimizer(name: str, lr: float, max_grad_norm: float, *, rmsprop_decay: float,
                      rmsprop_eps: float = 1e-5) -> optax.GradientTransformation:
    """``chain(clip_by_global_norm(max_grad_norm), inject_hyperparams(adam | rmsprop | radam)(learning_rate=lr, ...))``.

    ``name`` is ``"adam"`` or ``"radam"`` (optax's defaults) or ``"rmsprop"`` (``decay=rmsprop_decay``,
    ``eps=rmsprop_eps``). The learning rate is a hyperparameter of the state,
    ``opt_state[1].hyperparams["learning_rate"]``, where a traced (swept) value can be put.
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

"""Control flow that stays cheap under ``vmap``.

``jax.vmap`` turns a ``while_loop`` or ``cond`` with a per-element predicate into
"run for everyone, keep each element's old value with a ``select``": the select over
a large carry (a grid map) makes XLA copy it, and a batched ``cond`` computes both
branches every time. These two helpers carry a batching rule (``custom_vmap``,
applied again at every level of nested ``vmap``) that runs the work for the whole
batch, only while some element needs it, with no per-element select of the carry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array


def select(pred: Array, a: Any, b: Any) -> Any:
    """``a`` where ``pred`` else ``b``, leaf by leaf; ``pred`` indexes the leading axes."""
    return jax.tree.map(lambda x, y: jnp.where(pred.reshape(pred.shape + (1,) * (x.ndim - pred.ndim)), x, y), a, b)


def _batch(axis_size: int, in_batched: Any, tree: Any) -> Any:
    return jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))), tree, in_batched)


def while_any(cond: Callable[[Any], Array], body: Callable[[Any], Any], carry: Any) -> Any:
    """``lax.while_loop`` for a ``body`` that changes nothing that matters once ``cond`` is false.

    Under ``vmap`` a while loop runs while any element's ``cond`` holds and keeps
    each finished element's carry with a ``select``, which makes XLA copy the whole
    carry every iteration (the map, for the claim rounds). Here every element runs
    the body until none needs it, with no select, so the carry is updated in place.
    """

    @jax.custom_batching.custom_vmap
    def loop(carry):
        return jax.lax.while_loop(cond, body, carry)

    @loop.def_vmap
    def _batched(axis_size, in_batched, carry):
        carry = _batch(axis_size, in_batched[0], carry)
        out = while_any(lambda c: jax.vmap(cond)(c).any(), jax.vmap(body), carry)
        return out, jax.tree.map(lambda _: True, out)

    return loop(carry)


def when_any(pred: Array, fn: Callable, old: Any, *args: Any) -> Any:
    """``fn(*args)`` where the scalar ``pred`` holds, else ``old``; ``fn`` runs only when it is needed.

    Under ``vmap`` (any depth) ``fn`` runs for the whole batch, and only on the calls
    where ``pred`` holds for some element (a ``lax.cond`` on "any"); a plain
    ``jnp.where`` or a batched ``lax.cond`` would run it every time.
    """
    return when_some(pred, fn, old, *args, share=0.0)


def when_some(pred: Array, fn: Callable, old: Any, *args: Any, share: float = 0.125) -> Any:
    """:func:`when_any` for an ``fn`` that is costly per element (an episode reset with a warm-up).

    Under ``vmap`` ``fn`` runs only on the elements where ``pred`` holds, gathered into a
    batch of ``floor(share * batch)``; on the calls where more hold it runs on the whole
    batch as in :func:`when_any` (the small batch's work is then wasted). The gathering
    happens at the innermost ``vmap`` only; outer levels, and batches too small for a
    gathered element, behave as :func:`when_any` (``share=0``).
    """

    @jax.custom_batching.custom_vmap
    def pick(pred, old, args):
        return jax.lax.cond(pred, lambda: fn(*args), lambda: old)

    @pick.def_vmap
    def _batched(axis_size, in_batched, pred, old, args):
        pred, old, args = _batch(axis_size, tuple(in_batched), (pred, old, args))
        batched_fn = jax.vmap(fn)
        size = math.floor(share * axis_size)

        def every(p, o, *a):
            return select(p, batched_fn(*a), o)

        def gathered(p, o, *a):
            index = jnp.nonzero(p, size=size, fill_value=axis_size)[0]  # past the end: dropped on the way back
            out = batched_fn(*jax.tree.map(lambda x: x.at[index].get(mode="clip"), a))
            return jax.tree.map(lambda x, y: x.at[index].set(y, mode="drop"), o, out)

        def some(p, o, *a):
            return when_any(p.sum() > size, every, gathered(p, o, *a), p, o, *a)

        out = when_any(pred.any(), some if size else every, old, pred, old, *args)
        return out, jax.tree.map(lambda _: True, out)

    return pick(pred, old, args)

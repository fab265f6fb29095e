"""Initialisers that never call LAPACK.

flax's ``orthogonal`` (the default recurrent kernel of its LSTM and GRU cells, and PPO's
initialiser) takes a QR decomposition. Under ``vmap`` over seeds that is a batched LAPACK
``geqrf`` custom call, which jaxlib 0.10.2 splits over XLA:CPU's intra-op pool and waits on
(``ParallelBatchMap``); two of them running at once on a 2-worker pool wait for each other
forever - every thread parked on a futex, the run hung (seen here and in CI, with or without
``--xla_cpu_multi_thread_eigen=false``). The same Haar-distributed matrices come from
Gram-Schmidt written with matrix-vector products, which XLA compiles like any other op.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np


def orthonormal_columns(a: jax.Array) -> jax.Array:
    """The Q of ``a = QR`` (``[m, n]``, ``m >= n``) with ``diag(R) > 0``, by Gram-Schmidt applied twice."""
    m, n = a.shape
    cols = jnp.arange(n)

    def step(j, q):
        v = a[:, j]
        for _ in range(2):  # the second pass restores orthogonality lost to rounding
            v = v - q @ ((q.T @ v) * (cols < j))
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    return jax.lax.fori_loop(0, n, step, jnp.zeros_like(a))


def orthogonal(scale: float = 1.0, column_axis: int = -1):
    """Drop-in for ``flax.linen.initializers.orthogonal`` (same shapes and distribution), LAPACK-free."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) < 2:
            raise ValueError(f"orthogonal initialisation needs at least 2 dimensions, got shape {shape}")
        return _orthogonal(key, tuple(shape), jnp.dtype(dtype), scale, column_axis)

    return init


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _orthogonal(key: jax.Array, shape: tuple[int, ...], dtype, scale: float, column_axis: int) -> jax.Array:
    """``orthogonal(scale, column_axis)(key, shape, dtype)``, traced once per shape: flax re-checks every parameter's
    shape on every ``apply`` by tracing its initialiser, and tracing Gram-Schmidt's loop every time was most of that.
    Inside a program the call is inlined."""
    n_cols = shape[column_axis]
    n_rows = math.prod(shape) // n_cols
    tall = n_rows >= n_cols
    a = jax.random.normal(key, (n_rows, n_cols) if tall else (n_cols, n_rows), jnp.float32)
    q = orthonormal_columns(a)
    q = q if tall else q.T
    q = jnp.moveaxis(q.reshape(*np.delete(shape, column_axis), n_cols), -1, column_axis)
    return (scale * q).astype(dtype)


def lapack_free_qr() -> None:
    """Point jax's QR (what ``jax.random.orthogonal``, and so flax's ``orthogonal``, calls) at
    :func:`orthonormal_columns` for tall 2-D matrices in reduced mode: the same ``Q`` (``diag(R) > 0``) up to
    rounding, and no LAPACK call. For running code we do not own (JaxMARL's baselines, vmapped over seeds)
    without changing it; other shapes and modes keep jax's QR."""
    import jax._src.numpy.linalg as jnp_linalg

    lapack_qr = getattr(jnp_linalg.qr, "lapack_qr", jnp_linalg.qr)

    def qr(a, mode="reduced"):
        if a.ndim != 2 or mode != "reduced" or a.shape[0] < a.shape[1]:
            return lapack_qr(a, mode=mode)
        q = orthonormal_columns(a)
        return q, q.T @ a

    qr.lapack_qr = lapack_qr
    jnp_linalg.qr = qr

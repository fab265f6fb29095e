"""``benchmarks.bench_costs.matmul_flops`` counts a jaxpr's matrix FLOPs exactly: products and convolutions, a
scan's body times its length, a cond's costliest branch, nested jits and gradients; ``xla_costs`` counts XLA's
FLOPs and bytes with every scan run as often as it runs."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from benchmarks.bench_costs import matmul_flops, xla_costs


def _flops(fn, *args) -> float:
    return matmul_flops(jax.make_jaxpr(fn)(*args))


def test_a_product_and_a_batched_product():
    a, b = jnp.ones((3, 4)), jnp.ones((4, 5))
    assert _flops(jnp.matmul, a, b) == 2 * 3 * 4 * 5
    assert _flops(jnp.matmul, jnp.ones((6, 3, 4)), jnp.ones((6, 4, 5))) == 6 * 2 * 3 * 4 * 5
    assert _flops(lambda x: jnp.tanh(x) + 1.0, a) == 0  # elementwise work is not counted


def test_scans_multiply_and_conds_take_the_costliest_branch():
    a, b = jnp.ones((3, 4)), jnp.ones((4, 4))

    def scanned(a):
        return jax.lax.scan(lambda c, _: (c @ b, None), a, None, length=7)[0]

    assert _flops(scanned, a) == 7 * 2 * 3 * 4 * 4
    assert _flops(lambda p, x: jax.lax.cond(p, lambda y: y @ b @ b, lambda y: y @ b, x), True, a) == 2 * (2 * 3 * 4 * 4)
    assert _flops(jax.jit(lambda x: x @ b), a) == 2 * 3 * 4 * 4  # inside a nested jit


def test_a_gradient_counts_its_backward_products_and_a_convolution_its_windows():
    w = jnp.ones((4, 5))
    # forward x @ w, backward the gradient of w only (x is not differentiated): two products
    assert _flops(jax.grad(lambda w, x: (x @ w).sum()), w, jnp.ones((3, 4))) == 2 * (2 * 3 * 4 * 5)
    x, k = jnp.ones((2, 6, 6, 3)), jnp.ones((3, 3, 3, 8))  # NHWC input, HWIO kernel, SAME: 6 x 6 outputs
    conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    assert _flops(conv, x, k) == 2 * (2 * 6 * 6 * 8) * (3 * 3 * 3)


def test_xla_costs_count_every_run_of_a_scan_and_of_nested_scans():
    x = jnp.ones((250, 1000))  # 1 MB: one pass of sin(c) * 2 reads 1 MB and writes 1 MB, 250K FLOPs
    step = lambda c, _: (jnp.sin(c) * 2.0, None)  # noqa: E731
    flat = xla_costs(jax.make_jaxpr(lambda x: jax.lax.scan(step, x, None, length=10)[0])(x))
    nested = xla_costs(jax.make_jaxpr(
        lambda x: jax.lax.scan(lambda c, _: (jax.lax.scan(step, c, None, length=5)[0], None), x, None, length=3)[0])(x))
    for cost, runs in ((flat, 10), (nested, 15)):
        assert runs * 2e6 <= cost["bytes"] <= runs * 2e6 * 1.3  # XLA alone counts each body once: 2-3 passes
        assert runs * 2.5e5 <= cost["flops"] <= runs * 2.5e5 * 1.01

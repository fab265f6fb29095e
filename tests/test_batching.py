"""``envs_jax.batching``: loops and conditionals under (nested) ``vmap`` give the per-element results."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.batching import when_any, when_some, while_any
from envs_jax.wrappers import uniform_legal


def _count_up(c):
    """Raise ``x`` to ``goal`` one step at a time; a finished element stays where it is."""
    x, goal = c
    return jnp.minimum(x + 1, goal), goal


def test_while_any_matches_the_loop_of_each_element():
    x = jnp.zeros((3, 4), jnp.int32)
    goal = jnp.arange(12, dtype=jnp.int32).reshape(3, 4)
    plain = lambda x, g: jax.lax.while_loop(lambda c: c[0] < c[1], _count_up, (x, g))[0]
    ours = lambda x, g: while_any(lambda c: c[0] < c[1], _count_up, (x, g))[0]
    assert (jax.jit(jax.vmap(jax.vmap(ours)))(x, goal) == goal).all()
    assert (jax.vmap(ours)(x[0], goal[0]) == jax.vmap(plain)(x[0], goal[0])).all()
    assert ours(x[0, 0], goal[2, 3]) == 11  # unbatched: a plain loop
    # an unbatched argument is broadcast
    assert (jax.vmap(ours, in_axes=(None, 0))(jnp.int32(2), goal[1]) == jnp.maximum(goal[1], 2)).all()


def test_when_any_computes_only_where_asked_and_only_when_needed():
    runs = []

    def fn(x):  # counts the times it is executed (not traced): once per batch when it runs
        return jax.pure_callback(lambda v: runs.append(1) or np.asarray(v * 10), jax.ShapeDtypeStruct(x.shape, x.dtype),
                                 x, vmap_method="broadcast_all")

    pick = lambda p, v: when_any(p, fn, v, v)
    x = jnp.asarray([[1, 2], [3, 4]])
    nested = jax.jit(jax.vmap(jax.vmap(pick)))
    assert nested(jnp.asarray([[True, False], [False, False]]), x).tolist() == [[10, 2], [3, 4]]
    assert len(runs) == 1
    assert nested(jnp.zeros((2, 2), bool), x).tolist() == [[1, 2], [3, 4]]
    assert len(runs) == 1  # no element asked: nothing ran
    assert jax.vmap(pick)(jnp.asarray([False, True]), x[1]).tolist() == [3, 40]
    assert pick(jnp.asarray(True), x).tolist() == [[10, 20], [30, 40]]


def test_when_some_runs_only_on_the_elements_that_ask_and_falls_back_to_all():
    sizes = []

    def fn(x):  # records the batch it runs on
        return jax.pure_callback(lambda v: sizes.append(v.shape) or np.asarray(v * 10),
                                 jax.ShapeDtypeStruct(x.shape, x.dtype), x, vmap_method="broadcast_all")

    pick = jax.jit(jax.vmap(lambda p, v: when_some(p, fn, v, v, share=0.25)))
    x = jnp.arange(1, 17)
    few = jnp.zeros(16, bool).at[jnp.asarray([3, 11])].set(True)
    assert pick(few, x).tolist() == [v * 10 if v in (4, 12) else v for v in range(1, 17)]
    assert sizes == [(4,)]  # a quarter of the batch, gathered
    many = jnp.arange(16) % 3 == 0  # 6 of 16: more than a quarter
    sizes.clear()
    assert pick(many, x).tolist() == np.where(np.asarray(many), np.arange(1, 17) * 10, np.arange(1, 17)).tolist()
    assert sorted(sizes) == [(4,), (16,)]  # the gathered try is discarded, the whole batch runs
    sizes.clear()
    assert pick(jnp.zeros(16, bool), x).tolist() == list(range(1, 17)) and sizes == []
    # nested: gathered along the inner axis, the outer as when_any
    nested = jax.jit(jax.vmap(jax.vmap(lambda p, v: when_some(p, fn, v, v, share=0.25))))
    p2 = jnp.stack([few, jnp.zeros(16, bool)])
    assert (nested(p2, jnp.stack([x, x])) == jnp.where(p2, 10 * x, x)).all()
    # a batch too small to gather from, and no batch at all
    assert jax.vmap(lambda p, v: when_some(p, fn, v, v))(jnp.asarray([True, False]), x[:2]).tolist() == [10, 2]
    assert when_some(jnp.asarray(True), fn, x[:2], x[:2]).tolist() == [10, 20]


def test_uniform_legal_draws_each_legal_action_equally_often():
    mask = jnp.asarray([[1, 1, 1, 1, 1], [0, 0, 1, 0, 0], [1, 0, 1, 0, 1], [0, 1, 1, 0, 0]], bool)
    draws = jax.vmap(uniform_legal, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), 30000), mask)
    draws = np.asarray(draws)
    for row, legal in enumerate(np.asarray(mask)):
        freq = np.bincount(draws[:, row], minlength=5) / len(draws)
        assert (freq[~legal] == 0).all(), row
        np.testing.assert_allclose(freq[legal], 1 / legal.sum(), atol=0.015)

"""No learner calls LAPACK: a batched LAPACK custom call (flax's QR-based orthogonal
initialiser under ``vmap`` over seeds) can deadlock XLA:CPU's thread pool (see
:mod:`jaxmarl_lab.networks.init`), so the jitted programs of every trainer must be free of it.

Every registered learner's ``vmap(train)`` is checked by the learner contract
(``tests/test_learner_contract.py``); here, the value learners' recurrent variants (PPO's: ``tests/test_ppo.py``)."""

from __future__ import annotations

import jax
import pytest

import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners import make_train
from jaxmarl_lab.sweep import seed_keys

SMALL = dict(num_envs=2, total_steps=64)


@pytest.mark.parametrize("recurrent", ["gru", "lstm"])
def test_a_vmapped_update_of_a_recurrent_value_learner_calls_no_lapack(recurrent):
    env = envs_jax.make("goal")
    tr = make_train(learner_config("goal", "qmix", {**SMALL, "recurrent": recurrent}), env)
    text = jax.jit(jax.vmap(lambda k: tr.update(tr.init(k)))).lower(seed_keys(2)).as_text()
    assert "lapack" not in text.lower() and "geqrf" not in text.lower()


def test_lapack_free_qr_gives_flax_orthogonal_inits_without_lapack_and_the_same_q():
    import flax.linen as nn
    import jax._src.numpy.linalg as jnp_linalg
    import jax.numpy as jnp

    from jaxmarl_lab.networks.init import lapack_free_qr

    a = jax.random.normal(jax.random.key(0), (6, 4))
    q0, r0 = jnp_linalg.qr(a)
    init = jax.vmap(lambda k: nn.Dense(5, kernel_init=nn.initializers.orthogonal(1.3)).init(k, jnp.ones((1, 13))))
    original = jnp_linalg.qr
    lapack_free_qr()
    try:
        q1, r1 = jnp_linalg.qr(a)
        assert jnp.allclose(q1, q0 * jnp.sign(jnp.diag(r0)), atol=1e-5) and jnp.allclose(q1 @ r1, a, atol=1e-5)
        text = jax.jit(init).lower(seed_keys(2)).as_text().lower()  # a shape no other test draws: a fresh trace
        assert "lapack" not in text and "geqrf" not in text
        w = jax.jit(init)(seed_keys(2))["params"]["kernel"][1]  # [13, 5]: orthonormal columns, times 1.3
        assert jnp.allclose(w.T @ w, 1.3**2 * jnp.eye(5), atol=1e-5)
    finally:
        jnp_linalg.qr = original

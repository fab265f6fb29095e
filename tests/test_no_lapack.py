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

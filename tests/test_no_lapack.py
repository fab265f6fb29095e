"""No learner calls LAPACK: a batched LAPACK custom call (flax's QR-based orthogonal
initialiser under ``vmap`` over seeds) can deadlock XLA:CPU's thread pool (see
:mod:`jaxmarl_lab.networks.init`), so the jitted programs of every trainer must be free of it."""

from __future__ import annotations

import jax
import pytest

import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners import algorithms, make_train
from jaxmarl_lab.sweep import seed_keys

WORLD = {"udan": ("signal", {}), "manager": ("goal", {})}
SMALL = dict(num_envs=2, total_steps=64)


@pytest.mark.parametrize("algo", [*algorithms(), "qmix-gru"])
def test_a_vmapped_update_calls_no_lapack(algo):
    name, extra = algo.split("-")[0], ({"recurrent": "gru"} if algo.endswith("gru") else {})
    env_name, env_kw = WORLD.get(name, ("goal", {}))
    env = envs_jax.make(env_name, **env_kw)
    cfg = learner_config(env_name, name, {**SMALL, **extra})
    tr = make_train(cfg, env)
    text = jax.jit(jax.vmap(lambda k: tr.update(tr.init(k)))).lower(seed_keys(2)).as_text()
    assert "lapack" not in text.lower() and "geqrf" not in text.lower()

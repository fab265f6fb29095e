"""Curricula: stage switching at the right update, fresh worlds per stage, resume inside a stage."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmarl_lab.curriculum import CurriculumTrainer, Stage, curriculum_trainer, lazy_switch
from jaxmarl_lab.runner import run
from jaxmarl_lab.sweep import seed_keys

TINY = {"num_envs": 4, "rollout_len": 4, "buffer_size": 256, "batch_size": 16, "learning_starts": 32, "hidden": 16}


@pytest.fixture(scope="module")
def trainer():
    stages = [Stage(64, env={"n_agents": 1}), Stage(96, env={"n_agents": 3}, learner={"lr": 3e-4})]
    return curriculum_trainer("goal", "dqn", stages, learner=TINY)


@pytest.fixture(scope="module")
def full(trainer):
    return jax.jit(trainer.train)(jax.random.key(0))


def test_stages_switch_at_the_right_update(trainer, full):
    _, m = full
    assert trainer.num_updates == 4 + 6
    np.testing.assert_array_equal(np.asarray(m["stage"]), [0] * 4 + [1] * 6)
    np.testing.assert_array_equal(np.asarray(trainer.stage_of(jnp.arange(12))), [0] * 4 + [1] * 8)


def test_each_stage_plays_its_own_world(trainer, full):
    state, _ = full
    # after the switch every env was reset with stage 1's world: 3 agents in every episode
    assert np.asarray(state.ts.active).sum(-1).tolist() == [3] * 4
    first = jax.jit(trainer.init)(jax.random.key(0))
    assert np.asarray(first.ts.active).sum(-1).tolist() == [1] * 4


def test_learner_overrides_apply_per_stage(trainer):
    assert trainer.trainers[0].config.lr == 1e-3 and trainer.trainers[1].config.lr == 3e-4


def test_resume_inside_a_stage_equals_an_uninterrupted_run(trainer, tmp_path):
    keys = seed_keys(2)
    # the reference: the same chunked run, not interrupted (its chunk program is the resumed run's, compiled once;
    # a chunked run equals one call: tests/test_runner.py)
    ref_state, ref = run(trainer, keys, chunk=2, out_dir=None, progress=False)

    class Stop(Exception):
        pass

    def kill(done, metrics, state):
        if done >= 6:  # inside stage 1 (updates 5..10)
            raise Stop

    with pytest.raises(Stop):
        run(trainer, keys, chunk=2, out_dir=tmp_path, checkpoint_every=1, progress=False, callback=kill)
    state, metrics = run(trainer, keys, chunk=2, out_dir=tmp_path, checkpoint_every=1, progress=False, resume=True)
    for k in ref:
        assert metrics[k].shape == ref[k].shape == (2, trainer.num_updates)
        np.testing.assert_allclose(metrics[k], ref[k], rtol=1e-5, atol=1e-7, err_msg=k)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(ref_state.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_lazy_switch_equals_switch_under_vmap():
    branches = [lambda x: x + 1.0, lambda x: x * 10.0, lambda x: -x]
    idx = jnp.array([0, 2, 1, 2])
    x = jnp.arange(4.0)
    want = jax.vmap(lambda i, v: jax.lax.switch(i, branches, v))(idx, x)
    got = jax.vmap(lambda i, v: lazy_switch(i, branches, v, jnp.zeros(())))(idx, x)
    np.testing.assert_array_equal(got, want)


def test_bad_curricula_are_refused():
    with pytest.raises(ValueError, match="steps"):
        Stage(0)
    with pytest.raises(ValueError, match="at least one stage"):
        CurriculumTrainer([], [])
    with pytest.raises(ValueError, match="num_envs"):
        curriculum_trainer("goal", "dqn", [Stage(64), Stage(64, learner={"num_envs": 8})], learner=TINY)
    with pytest.raises(ValueError, match="slots"):
        curriculum_trainer("goal", "dqn", [Stage(64), Stage(64, env={"n_max": 4})], learner=TINY)

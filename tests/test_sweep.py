"""Sweeps with the real value trainer: seed i of a sweep is the single run of seed i, a grid point
is the single run with those hyperparameters, and bad inputs are refused.

Single runs and sweeps are different XLA programs (batched matmuls, traced vs constant
hyperparameters), so they agree to float tolerance, not bitwise.
"""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.common import get_hyperparam
from jaxmarl_lab.learners.value import make_train
from jaxmarl_lab.sweep import seed_keys, sweep

TINY = {"total_steps": 640, "learning_starts": 128, "batch_size": 32, "hidden": 16, "target_update": 4}
TOL = {"rtol": 1e-5, "atol": 1e-6}
LRS = [1e-4, 3e-3]


@pytest.fixture(scope="module")
def trainer():
    return make_train(learner_config("two_step", "vdn", TINY), envs_jax.make("two_step"))


@pytest.fixture(scope="module")
def single(trainer):
    return jax.jit(trainer.train)


@pytest.fixture(scope="module")
def grid(trainer):
    """2 learning rates x 2 discounts (the second is the config's), one seed (seed 1) each."""
    return sweep(trainer, seeds=1, grid={"lr": LRS, "gamma": [0.5, trainer.config.gamma]}, base_seed=1)


def _close(a, b) -> None:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **TOL)


def _pick(tree, i: int):
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def test_seed_i_of_a_sweep_is_the_single_run_of_seed_i(trainer, single):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 3 seeds do not divide over 2 host devices: runs unsharded
        res = sweep(trainer, seeds=3)
    assert res.names == () and res.points == [()]
    assert res.metrics["loss"].shape == (1, 3, trainer.num_updates)
    assert (res.metrics["loss"][0, :, -1] > 0).all()
    for i in range(3):
        state, metrics = single(jax.random.key(i))
        for k, v in metrics.items():
            np.testing.assert_allclose(res.metrics[k][0, i], v, **TOL, err_msg=f"seed {i}, {k}")
        _close(_pick(res.state.params, i), state.params)
    # and the seeds are different runs
    assert not np.allclose(res.metrics["loss"][0, 0], res.metrics["loss"][0, 1])
    assert not np.allclose(res.metrics["loss"][0, 1], res.metrics["loss"][0, 2])
    np.testing.assert_array_equal(jax.random.key_data(seed_keys(3)),
                                  jax.random.key_data(jax.vmap(jax.random.key)(np.arange(3))))


def test_grid_points_are_crossed_in_order(trainer, grid):
    gamma = trainer.config.gamma
    assert grid.names == ("lr", "gamma")
    assert grid.points == [(LRS[0], 0.5), (LRS[0], gamma), (LRS[1], 0.5), (LRS[1], gamma)]
    assert grid.metrics["loss"].shape == (4, 1, trainer.num_updates)
    np.testing.assert_allclose(np.asarray(grid.state.hp["lr"]), np.repeat(LRS, 2), rtol=1e-7)
    np.testing.assert_allclose(np.asarray(grid.state.hp["gamma"]), [0.5, gamma] * 2, rtol=1e-7)
    np.testing.assert_allclose(np.asarray(get_hyperparam(grid.state.opt, "learning_rate")), np.repeat(LRS, 2),
                               rtol=1e-7)
    # every point is a different run
    for i in range(4):
        for j in range(i):
            assert not np.allclose(grid.metrics["loss"][i, 0], grid.metrics["loss"][j, 0]), (i, j)
            pi, pj = _pick(grid.state.params, i), _pick(grid.state.params, j)
            assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(pi), jax.tree.leaves(pj), strict=True))


def test_grid_point_j_is_the_single_run_with_its_learning_rate(trainer, single, grid):
    for j, lr in enumerate(LRS):
        point = 2 * j + 1  # (lr, the config's gamma)
        state, metrics = single(jax.random.key(1), {"lr": lr})  # base_seed=1
        for k, v in metrics.items():
            np.testing.assert_allclose(grid.metrics[k][point, 0], v, **TOL, err_msg=f"lr={lr}, {k}")
        _close(_pick(grid.state.params, point), state.params)


@pytest.mark.parametrize("seeds", [0, -2])
def test_no_seeds_is_refused(trainer, seeds):
    with pytest.raises(ValueError, match="seeds"):
        sweep(trainer, seeds=seeds)


def test_an_empty_grid_list_is_refused(trainer):
    with pytest.raises(ValueError, match="lr"):
        sweep(trainer, seeds=2, grid={"lr": []})
    with pytest.raises(ValueError, match="gamma"):
        sweep(trainer, seeds=2, grid={"lr": [1e-3], "gamma": ()})


def test_a_hyperparameter_the_trainer_does_not_trace_is_refused(trainer):
    # sweep hands the grid to trainer.train(key, hp); tracing that is enough to see whether it is refused
    with pytest.raises(ValueError, match="eps_end"):
        jax.eval_shape(trainer.train, jax.random.key(0), {"eps_end": np.float32(0.5)})

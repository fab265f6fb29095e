"""The matrix games' rules: every joint action's payoff, the two-step transitions, the optima."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make

CLIMBING = [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]
KEY = jax.random.PRNGKey(0)


@functools.cache
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.step)


def optimum(env, *joint_actions):
    """``env.optimal_return`` of the state reached by the joint actions from the (fixed) start."""
    reset, step = jitted(env)
    state, _ = reset(KEY)
    for a in joint_actions:
        state, _ = step(KEY, state, jnp.asarray(a, jnp.int32))
    return float(env.optimal_return(state))


def play(env, *joint_actions):
    """Reset, then step with each joint action in turn; the list of time steps (reset's first)."""
    reset, step = jitted(env)
    state, ts = reset(KEY)
    out = [ts]
    for a in joint_actions:
        state, ts = step(KEY, state, jnp.asarray(a, jnp.int32))
        out.append(ts)
    return out


# ----------------------------------------------------------------------------- matrix
@pytest.fixture(scope="module")
def climbing():
    return make("matrix")


def test_climbing_game_spaces(climbing):
    env = climbing
    assert (env.n_max, env.num_actions, env.obs_shape, env.state_shape) == (2, 3, (1,), (1,))
    assert env.obs_dtype == jnp.float32 and env.obs_scale == 1.0
    ts = play(env)[0]
    np.testing.assert_array_equal(ts.obs, np.ones((2, 1), np.float32))
    np.testing.assert_array_equal(ts.state, [1.0])
    assert ts.active.all() and ts.action_mask.all()
    assert optimum(env) == 11.0 and optimum(env, [0, 0]) == 0.0  # nothing left once the move is made
    assert env.agent_range == (2, 2) and env.max_steps == 1 and env.obs_channels == ("state_1",)
    assert env.pos_extent is None and ts.pos is None


def test_climbing_game_pays_every_joint_action(climbing):
    for a0, a1 in itertools.product(range(3), repeat=2):
        ts = play(climbing, [a0, a1])[1]
        np.testing.assert_array_equal(ts.reward, [CLIMBING[a0][a1]] * 2)  # the same team reward for both
        assert ts.terminated and not ts.truncated and ts.active.all()
        assert (np.asarray(ts.obs) == 0).all() and (np.asarray(ts.state) == 0).all()  # the terminal state


def test_finished_game_pays_nothing_and_stays_over(climbing):
    ts = play(climbing, [0, 0], [0, 0], [1, 1])
    assert [float(t.reward[0]) for t in ts] == [0.0, 11.0, 0.0, 0.0]
    assert [bool(t.terminated) for t in ts] == [False, True, True, True]
    assert not any(bool(t.truncated) for t in ts)


def test_n_player_payoff():
    payoff = (((1, 2), (3, 4)), ((5, 6), (7, 9)))
    env = make("matrix", payoff=payoff, n_agents=3)
    assert env.n_max == 3 and env.num_actions == 2 and optimum(env) == 9.0 and env.agent_range == (3, 3)
    for a in itertools.product(range(2), repeat=3):
        np.testing.assert_array_equal(play(env, a)[1].reward, [payoff[a[0]][a[1]][a[2]]] * 3)


# ----------------------------------------------------------------------------- two-step
ONE, TWO_A, TWO_B = [1, 0, 0], [0, 1, 0], [0, 0, 1]
PAYOFF_2B = [[0, 1], [1, 8]]


@pytest.fixture(scope="module")
def two_step():
    return make("two_step")


def test_two_step_spaces(two_step):
    env = two_step
    assert (env.n_max, env.num_actions, env.obs_shape, env.state_shape) == (2, 2, (3,), (3,))
    assert env.obs_dtype == jnp.float32 and optimum(env) == 8.0
    assert env.agent_range == (2, 2) and env.max_steps == 2
    assert env.obs_channels == ("state_1", "state_2A", "state_2B") and env.channel("state_2B") == 2
    ts = play(env)[0]
    np.testing.assert_array_equal(ts.obs, [ONE, ONE])
    np.testing.assert_array_equal(ts.state, ONE)


@pytest.mark.parametrize("a0,code", [(0, TWO_A), (1, TWO_B)])
@pytest.mark.parametrize("a1", [0, 1])
def test_agent_0_picks_the_second_state(two_step, a0, code, a1):
    ts = play(two_step, [a0, a1])[1]
    np.testing.assert_array_equal(ts.obs, [code, code])
    np.testing.assert_array_equal(ts.state, code)
    np.testing.assert_array_equal(ts.reward, [0, 0])
    assert not ts.terminated and not ts.truncated and ts.active.all()


@pytest.mark.parametrize("branch", [0, 1])
def test_second_step_payoffs(two_step, branch):
    for a0, a1 in itertools.product(range(2), repeat=2):
        ts = play(two_step, [branch, 0], [a0, a1])[2]
        expect = 7 if branch == 0 else PAYOFF_2B[a0][a1]
        np.testing.assert_array_equal(ts.reward, [expect, expect])
        assert ts.terminated and not ts.truncated
        assert (np.asarray(ts.obs) == 0).all() and (np.asarray(ts.state) == 0).all()


def test_two_step_returns_and_after_the_end(two_step):
    ts = play(two_step, [1, 0], [1, 1], [1, 1])
    assert sum(float(t.reward[0]) for t in ts) == 8.0 == optimum(two_step)
    assert [bool(t.terminated) for t in ts] == [False, False, True, True]
    assert float(ts[3].reward[0]) == 0.0
    assert sum(float(t.reward[0]) for t in play(two_step, [0, 1], [0, 0])) == 7.0


def test_two_step_time_limit():
    ts = play(make("two_step", max_steps=1), [1, 1])[1]
    assert ts.truncated and not ts.terminated
    np.testing.assert_array_equal(ts.state, TWO_B)
    assert optimum(make("two_step", max_steps=1)) == 0.0  # the limit cuts the game before its payoff


def test_two_step_optimum_from_every_state(two_step):
    assert optimum(two_step, [0, 1]) == 7.0 and optimum(two_step, [1, 0]) == 8.0  # in 2A, in 2B
    assert optimum(two_step, [1, 0], [1, 1]) == 0.0  # the game is over


def test_custom_two_step_payoffs():
    env = make("two_step", payoff_2a=((1, 2), (3, 4)), payoff_2b=((0, 0), (0, 0)))
    assert optimum(env) == 4.0 and optimum(env, [1, 0]) == 0.0  # 2B pays nothing here
    assert float(play(env, [0, 0], [1, 0])[2].reward[0]) == 3.0


# ----------------------------------------------------------------------------- configs
BAD = [
    ("matrix", dict(payoff=((1, 2), (3,))), "payoff"),  # ragged
    ("matrix", dict(payoff=((1, 2, 3), (4, 5, 6))), "payoff"),  # agents with different action counts
    ("matrix", dict(payoff=(1, 2, 3)), "payoff"),  # one axis for two agents
    ("matrix", dict(payoff=(("a", "b"), ("c", "d"))), "payoff"),
    ("matrix", dict(payoff=((1, float("nan")), (0, 0))), "payoff"),
    ("matrix", dict(n_agents=0), "n_agents"),
    ("matrix", dict(max_steps=0), "max_steps"),
    ("matrix", dict(payof=((1,),)), "payof"),
    ("two_step", dict(payoff_2b=((1, 2, 3), (4, 5, 6), (7, 8, 9))), "payoff_2b"),
    ("two_step", dict(payoff_2a=(1, 2)), "payoff_2a"),
    ("two_step", dict(max_steps=0), "max_steps"),
    ("two_step", dict(n_agents=2), "n_agents"),
]


@pytest.mark.parametrize("name,overrides,word", BAD, ids=[f"{n}-{i}" for i, (n, _, _) in enumerate(BAD)])
def test_bad_config_raises(name, overrides, word):
    with pytest.raises(ValueError, match=word):
        make(name, **overrides)

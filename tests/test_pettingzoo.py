"""Every registered world as a PettingZoo ``ParallelEnv`` (``envs_jax.adapters.pettingzoo``): PettingZoo's own API
and seed tests on each world's small version, then the mapping's particulars (variable agent counts, agents
leaving, masks of mixed action spaces, the global state, frames, bad agents)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import envs_jax
from envs_jax.adapters.pettingzoo import parallel_env


def _small(name: str) -> dict:
    return dict(envs_jax.make(name).small)


@pytest.mark.parametrize("name", envs_jax.list_envs())
def test_pettingzoos_api_and_seed_tests_pass(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PettingZoo warns about optional API parts
        parallel_api_test(parallel_env(name, **_small(name)), num_cycles=30)
        parallel_seed_test(lambda: parallel_env(name, **_small(name)), num_cycles=10)


def test_inactive_slots_are_not_agents_and_agents_that_leave_are_terminated_then_dropped():
    env = parallel_env("goal", **_small("goal"))
    counts, left = set(), 0
    for seed in range(12):
        obs, infos = env.reset(seed=seed)
        counts.add(len(env.agents))
        assert set(obs) == set(infos) == set(env.agents) <= set(env.possible_agents)
        while env.agents:
            before = list(env.agents)
            actions = {a: env.action_space(a).sample(infos[a]["action_mask"]) for a in before}
            obs, rewards, terms, truncs, infos = env.step(actions)
            assert set(rewards) == set(terms) == set(truncs) == set(before)
            gone = set(before) - set(env.agents)
            if env.agents:  # the episode goes on: whoever left was terminated
                left += len(gone)
                assert all(terms[a] for a in gone) and not any(terms[a] for a in env.agents)
    assert len(counts) > 1  # the agent count is drawn per episode
    assert left > 0  # some agent reached its goal and left while others played on


def test_a_mixed_action_space_is_a_dict_with_the_discrete_leafs_mask():
    env = parallel_env("reach", **_small("reach"))
    _, infos = env.reset(seed=0)
    a = env.agents[0]
    space, mask = env.action_space(a), infos[a]["action_mask"]
    assert set(space.spaces) == {"move", "stop"} and mask["move"] is None and mask["stop"].shape == (2,)
    env.step({b: space.sample(infos[b]["action_mask"]) for b in env.agents})


def test_state_frames_and_errors():
    env = parallel_env("pursuit", render_mode="rgb_array", **_small("pursuit"))
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=3)
    assert env.state().shape == env.world.state_shape  # the minimap and the live counts
    stateless = parallel_env("pursuit", minimap=0, **_small("pursuit"))
    stateless.reset(seed=3)
    with pytest.raises(NotImplementedError, match="no global state"):
        stateless.state()  # pursuit without its minimap has none
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({"nobody": 0})
    assert parallel_env("pursuit", **_small("pursuit")).render() is None
    surround = parallel_env("surround", **_small("surround"))
    surround.reset(seed=1)
    assert surround.state().shape == surround.world.state_shape
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env("goal", render_mode="human")
    crossing = parallel_env("intersection", render_mode="rgb_array")
    crossing.reset(seed=0)
    picture = crossing.render()  # a world without a grid draws itself
    assert picture.dtype == np.uint8 and picture.ndim == 3 and picture.shape[-1] == 3
    with pytest.raises(NotImplementedError, match="not a grid world"):
        e = parallel_env("matrix", render_mode="rgb_array")
        e.reset(seed=0)
        e.render()

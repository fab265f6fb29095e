"""The JaxMARL bridge: shapes, jit/vmap, parity with JaxMARL's own step, auto-reset, a QMIX run."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jaxmarl = pytest.importorskip("jaxmarl")

from jaxmarl.environments.multi_agent_env import MultiAgentEnv, State  # noqa: E402
from jaxmarl.environments.spaces import Box, Discrete  # noqa: E402

from envs_jax.adapters import JaxMARLEnv  # noqa: E402
from envs_jax.wrappers import AutoReset, EpisodeStats  # noqa: E402
from jaxmarl_lab.learners.value import ValueConfig, make_train  # noqa: E402

SPREAD = "MPE_simple_spread_v3"


@pytest.fixture(scope="module")
def spread():
    return JaxMARLEnv(SPREAD)


def _stack(d, agents):
    return np.stack([np.asarray(d[a]) for a in agents])


class _Toy(MultiAgentEnv):
    """Two agents with different obs sizes and action counts, avail actions and a world state."""

    def __init__(self, continuous: bool = False):
        super().__init__(2)
        self.observation_spaces = {"agent_0": Box(-1, 1, (3,)), "agent_1": Box(-1, 1, (5,))}
        self.action_spaces = {"agent_0": Box(-1, 1, (2,)) if continuous else Discrete(4), "agent_1": Discrete(2)}
        self.max_steps = 3

    def get_obs(self, state):
        t = state.step.astype(jnp.float32)
        return {"agent_0": jnp.full(3, t), "agent_1": jnp.full(5, -t), "world_state": jnp.arange(7.0) + t}

    def reset(self, key):
        state = State(done=jnp.asarray(False), step=jnp.asarray(0))
        return self.get_obs(state), state

    def step_env(self, key, state, actions):
        state = State(done=state.step + 1 >= self.max_steps, step=state.step + 1)
        rewards = {"agent_0": actions["agent_0"].astype(jnp.float32), "agent_1": actions["agent_1"] * 10.0}
        dones = {"agent_0": state.done, "agent_1": state.done, "__all__": state.done}
        return self.get_obs(state), state, rewards, dones, {}

    def get_avail_actions(self, state):
        return {"agent_0": jnp.array([True, state.step % 2 == 0, True, False]), "agent_1": jnp.array([True, True])}


def test_shapes_and_dtypes(spread):
    assert (spread.n_max, spread.obs_shape, spread.num_actions) == (3, (18,), 5)
    assert spread.obs_dtype == jnp.float32 and spread.obs_scale == 1.0 and spread.state_shape == (54,)
    _, ts = jax.jit(spread.reset)(jax.random.key(0))
    assert ts.obs.shape == (3, 18) and ts.obs.dtype == jnp.float32
    assert ts.reward.shape == (3,) and ts.reward.dtype == jnp.float32
    assert ts.active.dtype == jnp.bool_ and bool(ts.active.all())
    assert ts.action_mask.shape == (3, 5) and bool(ts.action_mask.all())  # MPE has no avail actions
    assert ts.state.shape == (54,) and ts.state.dtype == jnp.float32
    assert ts.terminated.shape == () and ts.truncated.shape == ()
    np.testing.assert_array_equal(ts.state, ts.obs.reshape(-1))  # concatenated agent obs, as CTRolloutManager


def test_jit_vmap(spread):
    keys = jax.random.split(jax.random.key(1), 4)
    state, ts = jax.jit(jax.vmap(spread.reset))(keys)
    state, ts = jax.jit(jax.vmap(spread.step))(keys, state, jnp.ones((4, 3), jnp.int32))
    assert ts.obs.shape == (4, 3, 18) and ts.reward.shape == (4, 3) and ts.truncated.shape == (4,)
    assert np.isfinite(np.asarray(ts.reward)).all()


def test_matches_jaxmarl_step(spread):
    """Same key and actions: the same obs, rewards and episode end as JaxMARL's step_env."""
    raw = jaxmarl.make(SPREAD)
    key = jax.random.key(7)
    obs, inner = raw.reset(key)
    state, ts = spread.reset(key)
    np.testing.assert_array_equal(ts.obs, _stack(obs, raw.agents))
    step = jax.jit(spread.step)
    for t in range(raw.max_steps + 1):
        k = jax.random.fold_in(key, t)
        a = jax.random.randint(jax.random.fold_in(k, 1), (3,), 0, 5)
        obs, inner, rew, dones, _ = raw.step_env(k, inner, {ag: a[i] for i, ag in enumerate(raw.agents)})
        state, ts = step(k, state, a)
        np.testing.assert_allclose(ts.reward, _stack(rew, raw.agents), rtol=1e-6)
        np.testing.assert_allclose(ts.obs, _stack(obs, raw.agents), rtol=1e-6)
        assert bool(ts.done) == bool(dones["__all__"])
    assert bool(ts.truncated) and not bool(ts.terminated)  # MPE ends by its time limit only
    assert t + 1 == raw.max_steps + 1  # 26-step MPE episodes


def test_split_time_limit_off():
    env = JaxMARLEnv(SPREAD, split_time_limit=False)
    state, ts = env.reset(jax.random.key(0))
    for _ in range(env.jaxmarl_max_steps + 1):
        state, ts = env.step(jax.random.key(1), state, jnp.zeros(3, jnp.int32))
    assert bool(ts.terminated) and not bool(ts.truncated)


def test_auto_reset(spread):
    env = EpisodeStats(AutoReset(spread, final=True))
    keys = jax.random.split(jax.random.key(3), 2)
    state, ts = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    for t in range(2 * (spread.jaxmarl_max_steps + 1)):
        state, ts = step(jax.random.split(jax.random.fold_in(keys[0], t), 2), state, jnp.zeros((2, 3), jnp.int32))
        if t % (spread.jaxmarl_max_steps + 1) == spread.jaxmarl_max_steps:  # every 26th step ends an episode
            assert bool(ts.truncated.all())
            ep = ts.info["episode"]
            assert (np.asarray(ep["length"]) == spread.jaxmarl_max_steps + 1).all()
            assert (np.asarray(state.inner.inner.step) == 0).all()  # a fresh episode started
            assert not np.allclose(ts.info["final"].obs, ts.obs)  # the last obs of the old one is kept apart
            assert np.isfinite(np.asarray(ep["mean_return"])).all()
        else:
            assert not bool(ts.done.any()), t


def test_padding_masks_and_world_state():
    env = JaxMARLEnv(_Toy())
    assert (env.n_max, env.obs_shape, env.num_actions, env.state_shape) == (2, (5,), 4, (7,))
    state, ts = env.reset(jax.random.key(0))
    np.testing.assert_array_equal(ts.obs, [[0, 0, 0, 0, 0], [-0.0] * 5])
    np.testing.assert_array_equal(ts.state, np.arange(7.0))
    np.testing.assert_array_equal(ts.action_mask, [[True, True, True, False], [True, True, False, False]])
    state, ts = jax.jit(env.step)(jax.random.key(1), state, jnp.array([2, 3]))  # agent 1 has no action 3: -> 0
    np.testing.assert_array_equal(ts.reward, [2.0, 0.0])
    np.testing.assert_array_equal(ts.obs[0], [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(ts.action_mask[0], [True, False, True, False])
    # max_steps 3 with state.step: the end at step 3 is a truncation
    for _ in range(2):
        state, ts = env.step(jax.random.key(1), state, jnp.array([0, 0]))
    assert bool(ts.truncated) and not bool(ts.terminated)


def test_speaker_listener_pads():
    env = JaxMARLEnv("MPE_simple_speaker_listener_v4")
    assert env.obs_shape == (11,) and env.num_actions == 5
    _, ts = env.reset(jax.random.key(0))
    np.testing.assert_array_equal(ts.action_mask, [[True] * 3 + [False] * 2, [True] * 5])
    np.testing.assert_array_equal(ts.obs[0, 3:], 0.0)


def test_errors():
    with pytest.raises(ValueError, match="discrete"):
        JaxMARLEnv(_Toy(continuous=True))
    with pytest.raises(ValueError, match="discrete"):
        JaxMARLEnv(SPREAD, action_type="Continuous")
    with pytest.raises(ValueError, match="jaxmarl.make"):
        JaxMARLEnv(_Toy(), num_agents=3)


def test_qmix_gru_short_run(spread):
    cfg = ValueConfig(algo="qmix", recurrent="gru", num_envs=4, rollout_len=13, total_steps=4 * 13 * 6,
                      buffer_size=4 * 13 * 4, batch_size=4, learning_starts=4 * 13, eps_steps=200,
                      target_update=2, hidden=16, mixer_embed=8, hyper_embed=16, gamma=0.9)
    trainer = make_train(cfg, spread)
    state, metrics = jax.jit(trainer.train)(jax.random.key(0))
    assert metrics["loss"].shape == (6,)
    for k, v in metrics.items():
        assert np.isfinite(np.asarray(v)).all(), k
    assert float(metrics["loss"][-1]) > 0.0 and float(metrics["episodes"].sum()) >= 4  # 26-step episodes ended
    ret = trainer.greedy_returns(state.params, jax.random.key(1), 4)
    assert ret.shape == (4,) and all(math.isfinite(float(r)) for r in ret)

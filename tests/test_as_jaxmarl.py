"""Our worlds as JaxMARL ``MultiAgentEnv``s (``envs_jax.adapters.as_jaxmarl``): the dict-per-agent API, its
auto-reset, and an IPPO written the way JaxMARL's ``baselines/IPPO/ippo_ff_mpe.py`` is (batchify the agents'
dicts, ``jax.vmap(env.step)`` with the env's own auto-reset, GAE, clipped PPO epochs over minibatches), which
trains on pursuit through the bridge and reaches the known optimum of the signal world."""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax.training.train_state import TrainState

import envs_jax
from envs_jax.adapters.as_jaxmarl import JaxMARLWorld, multi_agent_env

PURSUIT = {**envs_jax.make("pursuit").small, "max_steps": 6}


def test_the_dict_per_agent_api_and_its_auto_reset():
    env = multi_agent_env("pursuit", **PURSUIT)
    world = env.world
    assert env.num_agents == world.n_max and env.agents == [f"agent_{i}" for i in range(world.n_max)]
    assert env.agent_classes == {"agent": env.agents}
    assert env.observation_space("agent_0").shape == (int(np.prod(world.obs_shape)),)
    assert env.action_space("agent_0").n == world.num_actions
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    view = world.observe(state)
    active = np.asarray(view.active)
    assert not active.all(), "the small pursuit starts with inactive slots"
    for i, a in enumerate(env.agents):
        np.testing.assert_allclose(obs[a], np.asarray(view.obs[i], np.float32).reshape(-1) * world.obs_scale)
        assert env.get_avail_actions(state)[a].tolist() == np.asarray(view.action_mask[i], int).tolist()
    assert ("world_state" in obs) == (world.state_shape is not None)

    step = jax.jit(env.step)
    key = jax.random.PRNGKey(1)
    for t in range(1, PURSUIT["max_steps"] + 1):
        key, k = jax.random.split(key)
        obs, state, rewards, dones, infos = step(k, state, {a: jnp.int32(0) for a in env.agents})
        assert set(rewards) == set(env.agents) and set(dones) == {*env.agents, "__all__"}
        assert bool(dones["__all__"]) == (t == PURSUIT["max_steps"])  # the time limit ends it for everyone
        if t < PURSUIT["max_steps"]:  # a slot that is not active is done
            assert [bool(dones[a]) for a in env.agents] == (~np.asarray(world.observe(state).active)).tolist()
    assert all(bool(dones[a]) for a in env.agents) and int(state.world.t) == 0  # the step returned a fresh episode
    assert set(infos) == set(world.info_spec())
    assert all(v.shape == (env.num_agents,) for v in infos.values())  # JaxMARL's per-agent shape


def test_a_mixed_action_spec_is_refused():
    with pytest.raises(ValueError, match="one Discrete or Box action"):
        JaxMARLWorld(envs_jax.make("reach"))


# ----------------------------------------------------------------------------- IPPO, JaxMARL's way
class ActorCritic(nn.Module):
    action_dim: int

    @nn.compact
    def __call__(self, x):
        h = nn.tanh(nn.Dense(64)(x))
        pi = nn.Dense(self.action_dim, kernel_init=nn.initializers.orthogonal(0.01))(nn.tanh(nn.Dense(64)(h)))
        v = nn.Dense(1)(nn.tanh(nn.Dense(64)(h)))
        return pi, v.squeeze(-1)


class Transition(NamedTuple):
    done: jax.Array
    action: jax.Array
    value: jax.Array
    reward: jax.Array
    log_prob: jax.Array
    obs: jax.Array


def batchify(x: dict, agents: list[str], n: int) -> jax.Array:
    return jnp.stack([x[a] for a in agents]).reshape((n, -1))


def unbatchify(x: jax.Array, agents: list[str], num_envs: int) -> dict:
    x = x.reshape((len(agents), num_envs))
    return {a: x[i] for i, a in enumerate(agents)}


def make_ippo(env, num_envs: int, num_steps: int, updates: int, lr: float, epochs: int = 4, minibatches: int = 4,
              gamma: float = 0.99, lam: float = 0.95, clip: float = 0.2, ent: float = 0.01):
    actors = env.num_agents * num_envs
    net = ActorCritic(env.action_space(env.agents[0]).n)

    def train(key):
        key, k_init, k_reset = jax.random.split(key, 3)
        params = net.init(k_init, jnp.zeros(env.observation_space(env.agents[0]).shape))
        ts = TrainState.create(apply_fn=net.apply, params=params,
                               tx=optax.chain(optax.clip_by_global_norm(0.5), optax.adam(lr, eps=1e-5)))
        obs, env_state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

        def update(runner, _):
            def env_step(runner, _):
                ts, env_state, last_obs, key = runner
                key, k_act, k_step = jax.random.split(key, 3)
                x = batchify(last_obs, env.agents, actors)
                logits, value = net.apply(ts.params, x)
                action = jax.random.categorical(k_act, logits)
                log_prob = jax.nn.log_softmax(logits)[jnp.arange(actors), action]
                obs, env_state, reward, done, _ = jax.vmap(env.step)(
                    jax.random.split(k_step, num_envs), env_state, unbatchify(action, env.agents, num_envs))
                t = Transition(batchify(done, env.agents, actors).squeeze(-1), action, value,
                               batchify(reward, env.agents, actors).squeeze(-1), log_prob, x)
                return (ts, env_state, obs, key), t

            runner, traj = jax.lax.scan(env_step, runner, None, num_steps)
            ts, env_state, last_obs, key = runner
            _, last_val = net.apply(ts.params, batchify(last_obs, env.agents, actors))

            def gae(carry, t):
                adv, next_value = carry
                delta = t.reward + gamma * next_value * (1 - t.done) - t.value
                adv = delta + gamma * lam * (1 - t.done) * adv
                return (adv, t.value), adv

            _, advantages = jax.lax.scan(gae, (jnp.zeros_like(last_val), last_val), traj, reverse=True)
            targets = advantages + traj.value

            def loss_fn(params, t, adv, target):
                logits, value = net.apply(params, t.obs)
                logp = jax.nn.log_softmax(logits)
                ratio = jnp.exp(logp[jnp.arange(len(t.action)), t.action] - t.log_prob)
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                actor = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip, 1 + clip) * adv).mean()
                entropy = -(jnp.exp(logp) * logp).sum(-1).mean()
                return actor + 0.5 * ((value - target) ** 2).mean() - ent * entropy

            def epoch(carry, _):
                ts, key = carry
                key, k = jax.random.split(key)
                flat = jax.tree.map(lambda x: x.reshape((num_steps * actors, *x.shape[2:])),
                                    (traj, advantages, targets))
                perm = jax.random.permutation(k, num_steps * actors)
                mbs = jax.tree.map(lambda x: x[perm].reshape((minibatches, -1, *x.shape[1:])), flat)

                def minibatch(ts, mb):
                    loss, grads = jax.value_and_grad(loss_fn)(ts.params, *mb)
                    return ts.apply_gradients(grads=grads), loss

                ts, losses = jax.lax.scan(minibatch, ts, mbs)
                return (ts, key), losses

            (ts, key), losses = jax.lax.scan(epoch, (ts, key), None, epochs)
            return (ts, env_state, last_obs, key), (traj.reward.mean(), losses.mean())

        runner, (rewards, losses) = jax.lax.scan(update, (ts, env_state, obs, key), None, updates)
        return runner[0].params, params, rewards, losses

    return train


def test_jaxmarl_style_ippo_trains_on_pursuit_through_the_bridge():
    env = multi_agent_env("pursuit", **PURSUIT)
    params, init, rewards, losses = jax.jit(make_ippo(env, num_envs=8, num_steps=8, updates=3, lr=3e-4))(
        jax.random.PRNGKey(0))
    assert rewards.shape == (3,) and np.isfinite(np.asarray(rewards)).all() and np.isfinite(np.asarray(losses)).all()
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), params, init)
    assert max(jax.tree.leaves(moved)) > 0.0


def test_jaxmarl_style_ippo_reaches_the_signal_worlds_independent_optimum():
    env = multi_agent_env("signal", n_agents=2, n_max=2)
    _, _, rewards, _ = jax.jit(make_ippo(env, num_envs=64, num_steps=4, updates=40, lr=3e-3))(jax.random.PRNGKey(0))
    # every agent's mean reward per round: 1/2 at chance; the best independent agents can do is (1 + 1/2) / 2 =
    # 0.75 (the speaker says its bit, the listener guesses): Signal.independent_return
    best = float(envs_jax.make("signal", n_agents=2, n_max=2).independent_return(
        envs_jax.make("signal", n_agents=2, n_max=2).init_state(jax.random.PRNGKey(0))))
    assert best == pytest.approx(0.75)
    assert float(rewards[0]) < 0.6 and float(rewards[-5:].mean()) > best - 0.05, rewards

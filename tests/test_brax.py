"""The brax bridge (``envs_jax.adapters.brax``): a world's team as a ``brax.envs.Env``, on which brax's own PPO
(``brax.training.agents.ppo``) trains."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")

from envs_jax.adapters.brax import BraxWorld, brax_env  # noqa: E402
from envs_jax.registry import make  # noqa: E402


def test_the_team_is_one_brax_agent():
    env = brax_env("reach", continuous_only=True, n_agents=2, speed=0.1)
    assert env.observation_size == 3 * 4 + 3 and env.action_size == 3 * 2 and env.episode_length == 20
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert state.obs.shape == (15,) and state.obs[-3:].tolist() == [1.0, 1.0, 0.0]  # the active flags
    pos = np.asarray(state.pipeline_state.pos)
    # brax acts in [-1, 1]: -1 is the Box's low (-1), 0 its middle; slot 0 moves left and down, slot 1 stays
    action = jnp.asarray([-1.0, -1.0, 0.0, 0.0, 1.0, 1.0])
    nxt = jax.jit(env.step)(state, action)
    want = np.clip(pos[:2] + np.asarray([[-0.1, -0.1], [0.0, 0.0]]), 0.0, 1.0)
    np.testing.assert_allclose(np.asarray(nxt.pipeline_state.pos)[:2], want, atol=1e-6)
    dist = np.linalg.norm(want - np.asarray(state.pipeline_state.target)[:2], axis=-1)
    assert float(nxt.reward) == pytest.approx(-dist.mean(), abs=1e-6)  # the team's mean reward
    assert float(nxt.done) == 0.0 and not np.array_equal(nxt.info["rng"], state.info["rng"])
    for _ in range(19):
        nxt = env.step(nxt, action)
    assert float(nxt.done) == 1.0  # the world's time limit


def test_a_spec_with_a_discrete_leaf_is_refused():
    with pytest.raises(ValueError, match="continuous box"):
        BraxWorld(make("reach"))  # {"move": Box, "stop": Discrete}
    with pytest.raises(ValueError, match="continuous box"):
        brax_env("pursuit")


def test_braxs_ppo_trains_on_reach():
    from brax.training.agents.ppo import train as ppo

    env = brax_env("reach", continuous_only=True)
    evals: list[float] = []
    ppo.train(env, num_timesteps=61_440, episode_length=env.episode_length, num_envs=32, batch_size=32,
              num_minibatches=4, unroll_length=20, num_updates_per_batch=4, learning_rate=3e-3, entropy_cost=1e-3,
              discounting=0.95, num_evals=2, num_eval_envs=32, seed=0,
              progress_fn=lambda step, m: evals.append(float(m["eval/episode_reward"])))
    # the team's episode return (minus the agents' mean distance to their targets, summed over the 20 steps)
    # before and after training: about -10 untrained; the optimum (Reach.optimal_return) averages about -1.2
    assert len(evals) == 2 and evals[1] > evals[0] + 3.0, evals

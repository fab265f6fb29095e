"""MA-POCA: the critic's action features and masks (a dead agent contributes nothing to the value, the others'
baselines or the loss; an agent's baseline does not see its own action), the group reward, and learning: the
two-step optimum and posthumous credit (an agent that dies for its team is credited with the team's later
reward)."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs_jax
from envs_jax.core import Box, Discrete, Env, Step, View
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.losses import poca_loss
from jaxmarl_lab.learners.poca import POCAConfig, make_train
from jaxmarl_lab.networks.poca import POCACritic, action_features

SPEC = {"drive": Box((2,), -1.0, 1.0), "fire": Discrete(3)}


def test_action_features_are_one_hot_and_clipped_in_key_order():
    action = {"drive": jnp.array([[0.5, -3.0]]), "fire": jnp.array([2])}
    np.testing.assert_array_equal(action_features(SPEC, action), [[0.5, -1.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(action_features(Discrete(2), jnp.array([1, 0])), [[0, 1], [1, 0]])


def _critic(n: int = 3, f: int = 5, d: int = 5):
    net = POCACritic(hidden=16, embed=8, heads=2)
    k = jax.random.split(jax.random.key(0), 3)
    obs, act = jax.random.normal(k[0], (4, n, f)), jax.random.normal(k[1], (4, n, d))
    active = jnp.array([[True, True, False]] * 4)
    return net, net.init(k[2], obs, act, active), obs, act, active


def test_inactive_agents_change_neither_the_value_nor_the_others_baselines():
    net, params, obs, act, active = _critic()
    v, b = net.apply(params, obs, act, active)
    noise = jax.random.normal(jax.random.key(9), obs.shape)
    v2, b2 = net.apply(params, obs.at[:, 2].set(noise[:, 2]), act.at[:, 2].add(7.0), active)
    np.testing.assert_allclose(v2, v, rtol=1e-6)
    np.testing.assert_allclose(b2[:, :2], b[:, :2], rtol=1e-6)
    # the group's value reads every active agent: changing agent 1's observation moves it
    assert not np.allclose(net.apply(params, obs.at[:, 1].set(noise[:, 1]), act, active)[0], v)


def test_a_baseline_ignores_its_own_action_and_reads_the_others():
    net, params, obs, act, active = _critic()
    _, b = net.apply(params, obs, act, active)
    _, b_own = net.apply(params, obs, act.at[:, 0].add(5.0), active)  # agent 0's action
    np.testing.assert_allclose(b_own[:, 0], b[:, 0], rtol=1e-6)
    assert not np.allclose(b_own[:, 1], b[:, 1])  # agent 1's baseline sees agent 0's action


def test_inactive_slots_contribute_nothing_to_the_loss():
    k = jax.random.split(jax.random.key(1), 8)
    b, n = 6, 3
    active = jnp.array([[True, True, False]] * b)
    args = dict(logp=-jax.random.uniform(k[0], (b, n)), ent=jax.random.uniform(k[1], (b, n)),
                value=jax.random.normal(k[2], (b,)), baseline=jax.random.normal(k[3], (b, n)),
                old_logp=-jax.random.uniform(k[4], (b, n)), old_value=jax.random.normal(k[5], (b,)),
                old_baseline=jax.random.normal(k[6], (b, n)), adv=jax.random.normal(k[7], (b, n)),
                ret=jax.random.normal(k[0], (b,)), active=active)
    hp = dict(clip=0.2, clip_value=True, vf_coef=0.5, baseline_coef=0.5, ent_coef=0.01)
    loss, aux = poca_loss(**args, **hp)
    junk = {name: args[name].at[:, 2].set(99.0) for name in ("logp", "ent", "baseline", "old_logp", "old_baseline",
                                                             "adv")}
    loss2, aux2 = poca_loss(**{**args, **junk}, **hp)
    np.testing.assert_allclose(loss2, loss, rtol=1e-6)
    for name in aux:
        np.testing.assert_allclose(aux2[name], aux[name], rtol=1e-6, err_msg=name)


def test_bad_configs_are_refused():
    for kw, field in ((dict(algo="ippo"), "algo"), (dict(embed=10, heads=4), "divisible"), (dict(heads=0), "heads"),
                      (dict(recurrent="gru"), "recurrent"), (dict(norm_value=True), "norm_value"),
                      (dict(baseline_coef=-1.0), "baseline_coef")):
        with pytest.raises(ValueError, match=field):
            POCAConfig(**kw)


def test_learns_the_two_step_optimum():
    env = envs_jax.make("two_step")
    tr = make_train(learner_config("two_step", "poca"), env)
    state, m = jax.jit(tr.train)(jax.random.key(0))
    best = float(env.optimal_return(env.init_state(jax.random.key(0))))
    assert float(tr.greedy_returns(state.params, jax.random.key(5), 32).mean()) == pytest.approx(best)
    assert np.isfinite(np.asarray(m["baseline_loss"])).all()


# ----------------------------------------------------------------------------- posthumous credit
@struct.dataclass
class HeroState:
    alive: jax.Array  # [2] bool
    saved: jax.Array  # [] bool: the hero gave its life
    t: jax.Array  # [] int32


class Hero(Env):
    """A test-only world of posthumous credit: two agents, three steps. At step 0 the hero (slot 0) either keeps
    safe (action 0: its own reward 0.2) or gives its life (action 1: it dies, reward 0); if it did, the team is
    paid a group reward of 1 (``info["group_reward"]``) at step 2, when the hero is long gone. The team's best is
    the sacrifice (1 > 0.2); a learner that ends an agent's credit at its death keeps the hero safe. The partner's
    actions do nothing."""

    name = "hero"
    obs_dtype = jnp.float32

    def __init__(self):
        self.n_max, self.num_actions, self.obs_shape = 2, 2, (5,)
        self.max_steps, self.agent_range = 3, (2, 2)
        self.cfg = SimpleNamespace(max_steps=3)

    def init_state(self, key):
        return HeroState(alive=jnp.ones(2, bool), saved=jnp.asarray(False), t=jnp.zeros((), jnp.int32))

    def transition(self, key, state, actions):
        first = state.t == 0
        sacrifice = first & (actions[0] == 1)
        reward = jnp.zeros(2).at[0].set(jnp.where(first & (actions[0] == 0), 0.2, 0.0))
        saved = state.saved | sacrifice
        t = state.t + 1
        group = jnp.where((t == 3) & saved, 1.0, 0.0)
        state = state.replace(alive=state.alive.at[0].set(state.alive[0] & ~sacrifice), saved=saved, t=t)
        return state, Step(reward=reward, terminated=t >= 3, truncated=jnp.asarray(False),
                           info={"group_reward": group})

    def info_spec(self):
        return {"group_reward": jnp.zeros((), jnp.float32)}

    def observe(self, state):
        obs = jnp.concatenate([jnp.eye(2), jnp.broadcast_to(jax.nn.one_hot(state.t, 3), (2, 3))], -1)
        obs = jnp.where(state.alive[:, None], obs, 0.0)
        mask = jnp.stack([jnp.ones(2, bool), state.alive], -1)
        return View(obs=obs, active=state.alive, action_mask=mask)


def test_an_agent_that_dies_for_its_team_is_credited_with_the_teams_later_reward():
    env = Hero()
    tr = make_train(POCAConfig(num_envs=16, rollout_len=6, total_steps=12_000, lr=3e-3, gamma=1.0, hidden=16,
                               embed=8, heads=2, torso="mlp", agent_id=False), env)
    state, m = jax.jit(tr.train)(jax.random.key(0))
    _, ts = env.reset(jax.random.key(1))
    action, _ = tr.act(state.params, jax.tree.map(lambda x: x[None], ts), jax.random.key(2), greedy=True)
    assert int(action[0, 0]) == 1  # the hero gives its life
    late = slice(-len(m["episodes"]) // 5, None)  # the last fifth of training: the sampling hero gives its life too
    assert float(m["sum/group_reward"][late].sum() / m["episodes"][late].sum()) > 0.9

"""PPO (IPPO/MAPPO): GAE by hand, reward mixing, masks, masked running normalisation, recurrent
agents, and learning on known optima."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs_jax
from envs_jax.core import Env, Step, View
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.onpolicy import (
    batch_stats,
    denormalise,
    gae,
    masked_normalise,
    mix_rewards,
    normalise,
    running_stats,
    update_stats,
)
from jaxmarl_lab.learners.ppo import PPOConfig, Rollout, make_train
from jaxmarl_lab.sweep import seed_keys


def test_gae_by_hand_with_a_truncation_and_a_termination():
    # step 1 is truncated (bootstrap from its own last observation, value 2.0, then cut),
    # step 3 terminates (no bootstrap: its next value 9.0 must be ignored)
    r = jnp.ones((4, 1))
    v = jnp.full((4, 1), 0.5)
    nv = jnp.array([[0.5], [2.0], [0.5], [9.0]])
    terminal = jnp.array([[0.0], [0.0], [0.0], [1.0]])
    cut = jnp.array([[0.0], [1.0], [0.0], [1.0]])
    adv, ret = gae(r, v, nv, terminal, cut, gamma=0.9, lam=0.5)
    want = np.array([0.95 + 0.45 * 2.3, 2.3, 0.95 + 0.45 * 0.5, 0.5])
    np.testing.assert_allclose(np.asarray(adv)[:, 0], want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret)[:, 0], want + 0.5, rtol=1e-6)


def test_reward_mixing():
    r = jnp.array([[1.0, 0.0, 3.0]])
    active = jnp.array([[True, True, False]])
    np.testing.assert_allclose(mix_rewards(r, active, 1.0), [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(mix_rewards(r, active, 0.0), [[0.5, 0.5, 0.0]])
    np.testing.assert_allclose(mix_rewards(r, active, 0.5), [[0.75, 0.25, 0.0]])


def test_masked_normalise_ignores_inactive_entries():
    x = jnp.array([1.0, 3.0, 100.0])
    m = jnp.array([True, True, False])
    np.testing.assert_allclose(masked_normalise(x, m), [-1.0, 1.0, 0.0], atol=1e-6)


def _batch(env, n, pad, key):
    """A hand-made minibatch of ``n`` live slots padded with ``pad`` inactive ones."""
    k = jax.random.split(key, 6)
    b = 8
    obs = jax.random.uniform(k[0], (b, n, *env.obs_shape))
    fields = dict(obs=obs, state=None, action=jax.random.randint(k[1], (b, n), 0, env.num_actions),
                  mask=jnp.ones((b, n, env.num_actions), bool), logp=-jax.random.uniform(k[2], (b, n)),
                  value=jax.random.normal(k[3], (b, n)), reward=jax.random.normal(k[4], (b, n)),
                  active=jnp.ones((b, n), bool), adv=jax.random.normal(k[5], (b, n)),
                  ret=jax.random.normal(k[0], (b, n)))
    if pad:
        def grow(name, x):
            if x is None:
                return None
            fill = jnp.zeros((b, pad, *x.shape[2:]), x.dtype)
            if name == "mask":
                fill = fill.at[..., 0].set(True)
            return jnp.concatenate([x, fill], 1)
        fields = {name: grow(name, x) for name, x in fields.items()}
    return Rollout(**fields)


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_padding_with_inactive_slots_changes_nothing(algo):
    cfg = PPOConfig(algo=algo, agent_id=False, num_envs=2, rollout_len=4, minibatches=1, torso="mlp")
    # pursuit without its minimap has no global state, so MAPPO's critic reads the masked mean of the observations
    small = make_train(cfg, envs_jax.make("pursuit", map_size=20, n_max=2, n_wolves=2, minimap=0))
    big = make_train(cfg, envs_jax.make("pursuit", map_size=20, n_max=3, n_wolves=2, minimap=0))
    params = jax.jit(small.init)(jax.random.key(0)).params
    key = jax.random.key(1)
    loss_small, aux_small = small.loss(params, _batch(small.base, 2, 0, key))
    loss_big, aux_big = big.loss(params, _batch(big.base, 2, 1, key))
    np.testing.assert_allclose(loss_small, loss_big, rtol=1e-5)
    for k in aux_small:
        np.testing.assert_allclose(aux_small[k], aux_big[k], rtol=1e-5, err_msg=k)


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_networks_applied_per_row_match_the_batched_ones(algo):
    # without agent ids the feed-forward actor and critic run on 2-D inputs: same loss, gradients and values
    # (the world without a global state: MAPPO's critic then reads the masked mean of the observations)
    cfg = PPOConfig(algo=algo, agent_id=False, num_envs=2, rollout_len=4, minibatches=1, torso="mlp")
    tr = make_train(cfg, envs_jax.make("pursuit", map_size=20, n_max=3, n_wolves=2, minimap=0))
    assert tr.flat_actor and tr.flat_critic
    params = jax.jit(tr.init)(jax.random.key(0)).params
    mb = _batch(tr.base, 2, 1, jax.random.key(1))
    obs = mb.obs.reshape(2, 4, *mb.obs.shape[1:])  # [2, 4, n, ...]: two leading axes

    def outputs():
        loss, grads = jax.value_and_grad(lambda p: tr.loss(p, mb)[0])(params)
        dist = tr.policy(params, obs, jnp.ones((*obs.shape[:3], tr.base.num_actions), bool))
        return loss, grads, dist.logits, tr.value(params, obs, None, jnp.ones(obs.shape[:3], bool))

    flat = outputs()
    tr.flat_actor = tr.flat_critic = False
    batched = outputs()
    for a, b in zip(jax.tree.leaves(flat), jax.tree.leaves(batched), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def two_step_optimum(env):
    return float(env.optimal_return(env.init_state(jax.random.key(0))))


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_learns_the_two_step_optimum(algo):
    env = envs_jax.make("two_step")
    tr = make_train(learner_config("two_step", algo), env)
    state, m = jax.jit(tr.train)(jax.random.key(0))
    assert float(tr.greedy_returns(state.params, jax.random.key(5), 32).mean()) == pytest.approx(two_step_optimum(env))
    assert np.isfinite(np.asarray(m["loss"])).all()


def test_learns_the_goal_optimum():
    env = envs_jax.make("goal", n_agents=1)
    tr = make_train(learner_config("goal", "ippo", {"total_steps": 30_000}), env)  # optimal from about 30K on
    state, _ = jax.jit(tr.train)(jax.random.key(0))
    key = jax.random.key(5)
    got = tr.greedy_returns(state.params, key, 128)
    start = jax.jit(jax.vmap(env.init_state))(jax.random.split(key, 128))
    best = jax.jit(jax.vmap(env.optimal_return))(start)
    assert float(got.mean()) == pytest.approx(float(best.mean()), abs=0.02)


def test_bad_configs_are_refused():
    for kw, field in ((dict(algo="nope"), "algo"), (dict(gamma=1.5), "gamma"), (dict(lr=0.0), "lr"),
                      (dict(num_envs=3, rollout_len=3, minibatches=2), "minibatches"), (dict(epochs=0), "epochs"),
                      (dict(recurrent="lstm"), "recurrent"), (dict(recurrent=True), "recurrent"),
                      (dict(norm_obs="yes"), "norm_obs"), (dict(norm_value=1), "norm_value"),
                      # recurrent minibatches hold whole env rollouts: 6 envs do not split in 4
                      (dict(recurrent="gru", num_envs=6, rollout_len=2, minibatches=4), "minibatches")):
        with pytest.raises(ValueError, match=field):
            PPOConfig(**kw)
    PPOConfig(recurrent="gru", num_envs=8, minibatches=4, norm_obs=True, norm_value=True)


# ----------------------------------------------------------------------------- a world that needs memory
@struct.dataclass
class CueState:
    cue: jax.Array  # [n_max] int32, each agent's own bit
    active: jax.Array  # [n_max] bool
    t: jax.Array  # [] int32


class Cue(Env):
    """A memory test (test-only world): each agent sees its own random bit at step 0 only, then
    ``delay`` steps of a clock alone; at step ``delay`` it is paid 1 for naming the bit, and the
    episode terminates. Optimum: 1 per agent; a memoryless policy can do no better than 0.5."""

    name = "cue"
    obs_dtype = jnp.float32

    def __init__(self, n_agents: int = 2, n_max: int = 3, delay: int = 2):
        self.n_agents, self.n_max, self.delay = n_agents, n_max, delay
        self.num_actions, self.obs_shape = 2, (delay + 2,)
        self.cfg = SimpleNamespace(max_steps=delay + 1)
        self.max_steps, self.agent_range = delay + 1, (n_agents, n_agents)
        self.memoryless_return = 0.5

    def optimal_return(self, state):
        return jnp.asarray(1.0)  # every agent names its bit

    def init_state(self, key):
        active = jnp.arange(self.n_max) < self.n_agents
        return CueState(cue=jax.random.randint(key, (self.n_max,), 0, 2), active=active, t=jnp.zeros((), jnp.int32))

    def transition(self, key, state, actions):
        paid = state.active & (state.t == self.delay) & (actions == state.cue)
        t = state.t + 1
        return state.replace(t=t), Step(reward=paid.astype(jnp.float32), terminated=t > self.delay,
                                        truncated=jnp.asarray(False), info={})

    def observe(self, state):
        clock = jnp.broadcast_to(jax.nn.one_hot(state.t, self.delay + 1), (self.n_max, self.delay + 1))
        cue = jnp.where(state.t == 0, 2.0 * state.cue - 1.0, 0.0)[:, None]
        obs = jnp.where(state.active[:, None], jnp.concatenate([clock, cue], -1), 0.0)
        mask = jnp.stack([jnp.ones(self.n_max, bool), state.active], -1)
        return View(obs=obs, active=state.active, action_mask=mask)


# ----------------------------------------------------------------------------- masked running normalisation
def test_running_stats_ignore_masked_entries():
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 3.0, (6, 5, 4)).astype(np.float32)
    mask = rng.random((6, 5)) < 0.6
    x[~mask] = 1e6  # garbage in the masked rows must not leak in
    st = update_stats(running_stats((4,)), jnp.asarray(x), jnp.asarray(mask))
    np.testing.assert_allclose(st.mean, x[mask].mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.var, x[mask].var(0), rtol=1e-4)
    assert float(st.count) == mask.sum()
    # an all-masked batch changes nothing; normalise / denormalise invert each other
    same = update_stats(st, jnp.asarray(x), jnp.zeros((6, 5), bool))
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(st), strict=True):
        np.testing.assert_array_equal(a, b)
    y = normalise(st, x[mask], clip=None)
    np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(y.std(0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(denormalise(st, y), x[mask], rtol=1e-4)
    # empty statistics normalise to the identity
    np.testing.assert_allclose(normalise(running_stats((4,)), x[mask][:3]), np.clip(x[mask][:3], -10, 10),
                               rtol=1e-6)


def test_merging_two_batches_equals_one_batch():
    rng = np.random.default_rng(1)
    x1, x2 = rng.normal(0.0, 1.0, (7, 3)), rng.normal(5.0, 2.0, (11, 3))
    m1, m2 = rng.random(7) < 0.5, rng.random(11) < 0.7
    two = update_stats(update_stats(running_stats((3,)), x1, m1), x2, m2)
    one = batch_stats(np.concatenate([x1, x2]), np.concatenate([m1, m2]))
    union = np.concatenate([x1[m1], x2[m2]])
    for st in (two, one):
        np.testing.assert_allclose(st.mean, union.mean(0), rtol=1e-5)
        np.testing.assert_allclose(st.var, union.var(0), rtol=1e-4)
        assert float(st.count) == len(union)


def _rollout(env, n, pad, key, trainer, steps=4, envs=2):
    """A hand-made time-major rollout ``[steps, envs, n + pad, ...]`` (uint8 observations, as grid
    worlds give them, whatever the world) whose ``pad`` extra slots are inactive and hold garbage; ``first`` and the
    stored hidden states when ``trainer`` is recurrent."""
    k = jax.random.split(key, 8)
    lead = (steps, envs, n)
    obs = jax.random.randint(k[0], (*lead, *env.obs_shape), 0, 256).astype(jnp.uint8)
    fields = dict(obs=obs, state=None, action=jax.random.randint(k[1], lead, 0, env.num_actions),
                  mask=jnp.ones((*lead, env.num_actions), bool), logp=-jax.random.uniform(k[2], lead),
                  value=jax.random.normal(k[3], lead), reward=jax.random.normal(k[4], lead),
                  active=jnp.ones(lead, bool), adv=jax.random.normal(k[5], lead),
                  ret=3.0 + 2.0 * jax.random.normal(k[6], lead))
    garbage = dict(obs=200, logp=-1.0, value=-40.0, reward=9.0, adv=7.0, ret=50.0)

    def grow(name, x, axis):
        if x is None or not pad:
            return x
        shape = list(x.shape)
        shape[axis] = pad
        fill = jnp.full(shape, garbage.get(name, 0), x.dtype)
        if name == "mask":
            fill = fill.at[..., 0].set(True)
        return jnp.concatenate([x, fill], axis)

    fields = {name: grow(name, x, 2) for name, x in fields.items()}
    if trainer.recurrent:
        h0 = jax.tree.map(lambda c: 0.5 * jax.random.normal(k[7], c.shape), trainer.initial_carry((envs, n)))
        fields["h0"] = jax.tree.map(lambda c: grow("h0", c, 1), h0)
        fields["first"] = jnp.zeros((steps, envs), bool).at[0, 0].set(True).at[2, 1].set(True)
    return Rollout(**fields)


@pytest.mark.parametrize("algo,recurrent", [("ippo", "none"), ("mappo", "none"), ("ippo", "gru")])
def test_padding_leaves_the_normalised_update_unchanged(algo, recurrent):
    # a whole learning step (return statistics, 2 epochs x 2 minibatches, input statistics) with
    # norm_obs and norm_value: inactive slots enter neither the statistics nor the gradients
    cfg = PPOConfig(algo=algo, agent_id=False, num_envs=2, rollout_len=4, epochs=2, minibatches=2, torso="mlp",
                    hidden=16, norm_obs=True, norm_value=True, recurrent=recurrent)
    small, big = make_train(cfg, Cue(n_max=2)), make_train(cfg, Cue(n_max=3))
    s = jax.jit(small.init)(jax.random.key(0))
    key = jax.random.key(1)
    b_small = jax.jit(lambda k: _rollout(small.base, 2, 0, k, small))(key)  # jitted: eager ops compile one by one
    b_big = jax.jit(lambda k: _rollout(big.base, 2, 1, k, big))(key)
    p_small, _, info_small = jax.jit(small.learn)(s.params, s.opt, b_small, key)
    p_big, _, info_big = jax.jit(big.learn)(s.params, s.opt, b_big, key)
    want = {"obs", "ret"} | ({"critic"} if algo == "mappo" else set())
    assert set(p_small["norm"]) == want
    assert float(p_small["norm"]["ret"].count) == 4 * 2 * 2  # the active slots only
    for path, a in jax.tree_util.tree_leaves_with_path(p_small):
        b = dict(jax.tree_util.tree_leaves_with_path(p_big))[path]
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    for k in info_small:
        np.testing.assert_allclose(info_small[k], info_big[k], rtol=2e-4, atol=1e-6, err_msg=k)
    # the input statistics took in the rollout's uint8 observations cast to float (no uint8 overflow)
    # after the active slots of the first reset (where the statistics start)
    obs = np.asarray(b_small.obs, np.float64).reshape(-1, small.base.obs_shape[0])
    merged = np.concatenate([np.asarray(s.ts.obs)[np.asarray(s.ts.active)], obs])
    np.testing.assert_allclose(p_small["norm"]["obs"].mean, merged.mean(0), rtol=1e-4)
    np.testing.assert_allclose(p_small["norm"]["obs"].var, merged.var(0), rtol=1e-4)


def test_norm_obs_and_norm_value_learn_the_two_step_optimum():
    env = envs_jax.make("two_step")
    tr = make_train(learner_config("two_step", "ippo", {"norm_obs": True, "norm_value": True}), env)
    state, m = jax.jit(tr.train)(jax.random.key(0))
    assert float(tr.greedy_returns(state.params, jax.random.key(5), 32).mean()) == pytest.approx(two_step_optimum(env))
    assert np.isfinite(np.asarray(m["loss"])).all()
    ret = state.params["norm"]["ret"]
    assert float(ret.count) > 0 and float(ret.var) > 0


# ----------------------------------------------------------------------------- recurrent PPO
def _cue_config(**kw):
    return PPOConfig(**{**dict(num_envs=16, rollout_len=12, total_steps=6_000, minibatches=2, lr=3e-3, gamma=0.9,
                               hidden=16, torso="mlp", agent_id=False), **kw})


def test_recurrent_ippo_remembers_the_cue_and_feed_forward_cannot():
    env = Cue()
    got = {}
    for rec in ("gru", "none"):
        tr = make_train(_cue_config(recurrent=rec), env)
        state, m = jax.jit(tr.train)(jax.random.key(0))
        assert np.isfinite(np.asarray(m["loss"])).all()
        got[rec] = float(tr.greedy_returns(state.params, jax.random.key(5), 64).mean())
    assert got["gru"] == pytest.approx(float(env.optimal_return(env.init_state(jax.random.key(0)))))
    assert got["none"] < 0.75  # chance on a bit it cannot see (0.5 in expectation)


def test_the_recurrent_loss_replays_the_rollout():
    # re-unrolled from the stored hidden states, the networks give the rollout's own log-probabilities
    # and values (ratio 1 at the first epoch), also in a second rollout that starts mid-carry
    tr = make_train(_cue_config(recurrent="gru", rollout_len=5, norm_obs=True, norm_value=True), Cue())
    s = jax.jit(tr.init)(jax.random.key(0))  # one program, not op by op
    rollout = jax.jit(tr._rollout)
    for _ in range(2):
        s, batch, _ = rollout(s)
        logp, _, v = jax.jit(tr._unroll)(s.params, batch)
        act = np.asarray(batch.active)
        np.testing.assert_allclose(np.asarray(logp)[act], np.asarray(batch.logp)[act], atol=1e-5)
        v = denormalise(s.params["norm"]["ret"], v)
        np.testing.assert_allclose(np.asarray(v)[act], np.asarray(batch.value)[act], atol=1e-5)
    assert bool(batch.first.any()) and not bool(batch.first[0].all())  # episodes start inside a rollout


def test_recurrent_and_normalised_ppo_call_no_lapack():
    env = envs_jax.make("goal")
    for algo in ("ippo", "mappo"):
        tr = make_train(learner_config("goal", algo, dict(num_envs=2, minibatches=2, total_steps=64, recurrent="gru",
                                                          norm_obs=True, norm_value=True)), env)
        text = jax.jit(jax.vmap(lambda k: tr.update(tr.init(k)))).lower(seed_keys(2)).as_text()  # noqa: B023
        assert "lapack" not in text.lower() and "geqrf" not in text.lower()

"""The value-based learners (DQN, VDN, QMIX, manager) on worlds with known optima, their masks,
determinism, the runner with the real trainer (chunked == one call, resume, checkpoints, NaN guard)
and config validation.

Trained runs are shared through module-scoped fixtures; everything else uses tiny configs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from jaxmarl_lab import checkpoint
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.common import get_hyperparam
from jaxmarl_lab.learners.value import Sequence, Transition, ValueConfig, ValueTrainer, make_train
from jaxmarl_lab.networks import QMixer
from jaxmarl_lab.runner import run, train_in_one_call
from jaxmarl_lab.sweep import seed_keys

ROOT = Path(__file__).resolve().parents[1]


def _raw(x) -> np.ndarray:
    if jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def _assert_tree_equal(a, b) -> None:
    la, ta = jax.tree_util.tree_flatten_with_path(a)
    lb, tb = jax.tree_util.tree_flatten_with_path(b)
    assert tb == ta
    for (path, x), (_, y) in zip(la, lb, strict=True):
        assert _raw(x).dtype == _raw(y).dtype, jax.tree_util.keystr(path)
        np.testing.assert_array_equal(_raw(x), _raw(y), err_msg=jax.tree_util.keystr(path))


def _assert_trees_close(a, b, **tol) -> None:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, **tol)


def _agent_params(tr: ValueTrainer, key: jax.Array):
    """Fresh agent-network parameters of a (non-recurrent) trainer."""
    obs = jnp.zeros((tr.n, *tr.base.obs_shape), jnp.float32)
    if tr.config.algo == "manager":
        return tr.net.init(key, obs, jnp.ones(tr.n))
    return tr.net.init(key, obs)


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.glob("metrics_seed*"))}


# ============================================================================ learning: known optima


@pytest.fixture(scope="module")
def two_step_runs():
    """``get(algo, **overrides) -> (trainer, state [2 seeds], metrics, greedy returns [2, 64])``, cached."""
    cache: dict = {}

    def get(algo: str, **overrides):
        k = (algo, tuple(sorted(overrides.items())))
        if k not in cache:
            tr = make_train(learner_config("two_step", algo, overrides), envs_jax.make("two_step"))
            state, metrics = jax.jit(jax.vmap(tr.train))(seed_keys(2))
            ret = jax.jit(jax.vmap(lambda p, key: tr.greedy_returns(p, key, 64)))(state.params, seed_keys(2, 100))
            cache[k] = (tr, state, jax.device_get(metrics), np.asarray(ret))
        return cache[k]

    return get


@pytest.mark.parametrize("algo", ["qmix", "vdn", "dqn", "manager"])
def test_two_step_reaches_the_optimum(two_step_runs, algo):
    tr, state, metrics, ret = two_step_runs(algo)
    assert float(tr.base.optimal_return(tr.base.init_state(jax.random.key(0)))) == 8.0
    np.testing.assert_array_equal(ret, 8.0)  # both seeds, every greedy episode
    assert {"loss", "q", "return", "episodes", "epsilon"} <= set(metrics)
    for v in metrics.values():
        assert v.shape == (2, tr.num_updates) and np.isfinite(v).all()
    np.testing.assert_allclose(metrics["epsilon"][:, -1], tr.config.eps_end, rtol=1e-6)
    # no learning before learning_starts: loss and q are reported as 0
    env_steps = tr.steps_per_update * np.arange(1, tr.num_updates + 1)
    early = env_steps < tr.config.learning_starts
    assert early.any() and (metrics["loss"][:, early] == 0).all() and (metrics["q"][:, early] == 0).all()
    assert (metrics["loss"][:, ~early] > 0).any()


def test_two_step_greedy_policy_is_the_optimal_one(two_step_runs):
    tr, state, _, _ = two_step_runs("qmix")
    obs = jnp.eye(3)[:, None, :].repeat(2, 1)  # the one-hot game states (1, 2A, 2B), seen by both agents
    q = jax.vmap(lambda p: tr.q_values(p, obs, jnp.ones((3, 2), bool)))(state.params)  # [seeds, 3, n, A]
    greedy = np.asarray(q.argmax(-1))
    assert (greedy[:, 0, 0] == 1).all()  # agent 0 goes to 2B
    assert (greedy[:, 2] == 1).all()  # then both play action 1 (payoff 8)


def test_goal_single_agent_dqn_walks_straight_to_the_goal():
    env = envs_jax.make("goal", n_agents=1)
    tr = make_train(learner_config("goal", "dqn"), env)
    state, _ = jax.jit(tr.train)(jax.random.key(0))
    key, episodes = jax.random.key(7), 256
    got = np.asarray(jax.jit(lambda p, k: tr.greedy_returns(p, k, episodes))(state.params, key))
    starts = jax.jit(jax.vmap(env.init_state))(jax.random.split(key, episodes))
    assert (np.asarray(starts.n_agents) == 1).all()
    best = np.asarray(jax.jit(jax.vmap(env.optimal_return))(starts))  # the per-agent mean (one agent)
    assert best.min() > 0.5 and len(np.unique(best)) > 3  # varied starts, all reachable in time
    hit = np.isclose(got, best, atol=1e-5)
    assert hit.mean() >= 0.95, f"greedy == optimal on only {hit.mean():.1%} of episodes"
    assert abs(got.mean() - best.mean()) <= 0.01
    assert (got <= best + 1e-5).all()  # nothing beats the optimum


# ============================================================================ per-agent parameters


def test_per_agent_dqn_learns_two_step_with_its_own_parameters_per_slot(two_step_runs):
    tr, state, _, ret = two_step_runs("dqn", share_params=False)
    np.testing.assert_array_equal(ret, 8.0)
    leaves = jax.tree_util.tree_flatten_with_path(state.params)[0]
    assert leaves
    for path, x in leaves:
        assert x.shape[:2] == (2, tr.n), jax.tree_util.keystr(path)  # [seeds, n_max, ...]
        assert not np.allclose(x[:, 0], x[:, 1]), jax.tree_util.keystr(path)
    # slot 0's values depend on slot 0's parameters only
    params = jax.tree.map(lambda x: x[0], state.params)
    other = jax.tree.map(lambda x: x.at[1].multiply(-3.0), params)
    obs = jnp.eye(3)[:, None, :].repeat(2, 1)
    active = jnp.ones((3, 2), bool)
    q, q2 = tr.q_values(params, obs, active), tr.q_values(other, obs, active)
    np.testing.assert_array_equal(q[:, 0], q2[:, 0])
    assert not np.allclose(q[:, 1], q2[:, 1])


# ============================================================================ masks


N, K = 2, 2  # real slots, padding slots
SMALL = {"hidden": 16, "mixer_embed": 8, "hyper_embed": 12, "num_envs": 16, "rollout_len": 16, "torso": "mlp",
         "agent_id": False}


def _goal(n_max: int):
    return envs_jax.make("goal", n_agents=(1, 2), n_max=n_max, max_steps=6)


@pytest.fixture(scope="module")
def goal_batch() -> Transition:
    """Hand-built transitions ``[B, N, ...]`` of the goal world, as the trainer stores them: 1 or 2 agents,
    some arriving (active, then not), episodes ending when all arrived; observations and state are the
    slots' coordinates, zero for empty slots, and empty slots may only take the no-op."""
    rng = np.random.default_rng(0)
    b, env = 256, _goal(N)
    active = np.stack([np.ones(b, bool), rng.random(b) < 0.6], 1)
    arrived = active & (rng.random((b, N)) < 0.3)
    nxt = active & ~arrived
    obs = np.where(active[..., None], rng.random((b, N, 4)), 0.0).astype(np.float32)
    next_obs = np.where(nxt[..., None], np.clip(obs + rng.normal(0, 0.2, obs.shape), 0, 1), 0.0).astype(np.float32)
    mask = np.zeros((b, N, env.num_actions), bool)
    mask[..., env.noop] = True
    fields = dict(obs=obs, action=np.where(active, rng.integers(0, env.num_actions, (b, N)), env.noop).astype(np.int32),
                  reward=np.where(arrived, 1.0, np.where(active, -0.05, 0.0)).astype(np.float32), active=active,
                  next_obs=next_obs, next_active=nxt, next_mask=mask | nxt[..., None], terminated=~nxt.any(-1),
                  state=obs.reshape(b, -1), next_state=next_obs.reshape(b, -1))
    if "first" in {f.name for f in dataclasses.fields(Transition)}:  # recurrent agents' episode starts
        fields["first"] = rng.random(b) < 0.2
    batch = Transition(**jax.tree.map(jnp.asarray, fields))
    assert batch.terminated.any() and (~active).any() and (active & ~nxt).any()
    return batch


def _pad(batch: Transition, k: int, noop: int) -> Transition:
    """The same transitions in a world with ``k`` more slots, all of them inactive."""

    def slots(x, value=0):
        return jnp.pad(x, [(0, 0), (0, k)] + [(0, 0)] * (x.ndim - 2), constant_values=value)

    b, n, a = batch.next_mask.shape
    no_op_only = jnp.zeros((b, k, a), bool).at[..., noop].set(True)

    def state(s):  # the goal world's state: 4 coordinates per slot, zero for empty slots
        return None if s is None else slots(s.reshape(b, n, -1)).reshape(b, -1)

    return batch.replace(obs=slots(batch.obs), action=slots(batch.action, noop), reward=slots(batch.reward),
                         active=slots(batch.active, False), next_obs=slots(batch.next_obs),
                         next_active=slots(batch.next_active, False),
                         next_mask=jnp.concatenate([batch.next_mask, no_op_only], 1),
                         state=state(batch.state), next_state=state(batch.next_state))


def _cut(tree: dict, with_state: bool, embed: int) -> dict:
    """The N-slot version of N+K-slot QMIX parameters (or gradients): the hypernetworks' first
    ``4 N`` input rows when they read the world's state (4 coordinates per slot), and the first
    ``N * embed`` columns of W1's output layer (row-major ``(n, embed)``: the first N agents')."""
    padded_state, padded_w1 = 4 * (N + K), (N + K) * embed

    def cut(path, x):
        if with_state and jax.tree_util.keystr(path).endswith("['kernel']") and x.shape[0] == padded_state:
            x = x[: 4 * N]
        if x.shape[-1] == padded_w1:
            x = x[..., : N * embed]
        return x

    return {"agent": tree["agent"], "mixer": jax.tree_util.tree_map_with_path(cut, tree["mixer"])}


def _pair(algo: str, with_state: bool):
    """Trainers on the N- and N+K-slot worlds and ``(params, target)`` of the same meaning for each."""
    small = make_train(learner_config("goal", algo, SMALL), _goal(N))
    big = make_train(learner_config("goal", algo, SMALL), _goal(N + K))
    p_big = {"agent": _agent_params(big, jax.random.key(1))}
    t_big = {"agent": _agent_params(big, jax.random.key(2))}
    if algo != "qmix":  # agent_id=False: AgentQ's parameters do not depend on n_max
        return small, big, (p_big, t_big), (p_big, t_big)
    embed = small.config.mixer_embed
    s_dim = 4 * (N + K) if with_state else 4  # the world's state, or the mean observation
    for tree, key in ((p_big, 4), (t_big, 5)):
        tree["mixer"] = big.mixer.init(jax.random.key(key), jnp.zeros(N + K), jnp.zeros(s_dim), jnp.ones(N + K))
    shapes = [x.shape for x in jax.tree.leaves(p_big["mixer"])]
    assert sum(s[-1] == (N + K) * embed for s in shapes) == 2  # W1's kernel and bias, nothing else
    assert sum(len(s) == 2 and s[0] == 4 * (N + K) for s in shapes) == (4 if with_state else 0)
    return small, big, (_cut(p_big, with_state, embed), _cut(t_big, with_state, embed)), (p_big, t_big)


MASK_CASES = [("dqn", True), ("vdn", True), ("qmix", True), ("qmix", False)]


@pytest.mark.parametrize(("algo", "with_state"), MASK_CASES, ids=["dqn", "vdn", "qmix-state", "qmix-obs-mean"])
def test_padding_with_inactive_slots_changes_nothing(goal_batch, algo, with_state):
    batch = goal_batch if with_state else goal_batch.replace(state=None, next_state=None)
    padded = _pad(batch, K, _goal(N).noop)
    small, big, (p, t), (pb, tb) = _pair(algo, with_state)
    # one program each (op by op, the losses and their gradients take most of this test's time)
    grad_small, grad_big = (jax.jit(jax.value_and_grad(m.loss, has_aux=True)) for m in (small, big))
    for gamma in (0.95, 1.0):
        (l1, q1), g1 = grad_small(p, t, batch, gamma)
        (l2, q2), g2 = grad_big(pb, tb, padded, gamma)
        assert float(l1) > 0
        np.testing.assert_allclose(l2, l1, rtol=1e-5)
        np.testing.assert_allclose(q2[:, :N], q1, rtol=1e-5, atol=1e-6)
        # the "q" metric of update: the same mean over the active slots (a plain mean would count padding)
        np.testing.assert_allclose(big.q_metric(q2, padded), small.q_metric(q1, batch), rtol=1e-5)
        assert not np.isclose(q2.mean(), q1.mean(), rtol=1e-3)
        # the same gradient on the shared parameters, zero gradient on the padded mixer columns
        _assert_trees_close(g2["agent"], g1["agent"], rtol=1e-4, atol=1e-6)
        if algo == "qmix":
            g2_cut = _cut(g2, with_state, small.config.mixer_embed)
            _assert_trees_close(g2_cut["mixer"], g1["mixer"], rtol=1e-4, atol=1e-6)
            w1_grad = [x for x in jax.tree.leaves(g2["mixer"]) if x.shape[-1] == (N + K) * small.config.mixer_embed]
            assert w1_grad and all((np.asarray(x)[..., N * small.config.mixer_embed:] == 0).all() for x in w1_grad)
    # team values of the current and of the next (bootstrap) step
    act1, act2 = batch.active.astype(jnp.float32), padded.active.astype(jnp.float32)
    for obs, st, a1, a2, params in (("obs", "state", act1, act2, (p, pb)),
                                    ("next_obs", "next_state", batch.next_active.astype(jnp.float32),
                                     padded.next_active.astype(jnp.float32), (t, tb))):
        qs1 = small.q_values(params[0], getattr(batch, obs), a1 > 0).max(-1)
        qs2 = big.q_values(params[1], getattr(padded, obs), a2 > 0).max(-1)
        np.testing.assert_allclose(qs2[:, :N], qs1, rtol=1e-5, atol=1e-6)
        if algo != "dqn":
            tot1 = small.mix(params[0], qs1, getattr(batch, obs), getattr(batch, st), a1)
            tot2 = big.mix(params[1], qs2, getattr(padded, obs), getattr(padded, st), a2)
            np.testing.assert_allclose(tot2, tot1, rtol=1e-5, atol=1e-5)


def test_padding_test_detects_a_leaking_padded_slot(goal_batch):
    """The comparison above can fail: a padded slot that counts as active changes the loss."""
    padded = _pad(goal_batch, K, _goal(N).noop)
    leaky = padded.replace(active=padded.active.at[:, N].set(True), reward=padded.reward.at[:, N].set(1.0))
    small, big, (p, t), (pb, tb) = _pair("vdn", True)
    l1 = small.loss(p, t, goal_batch, 0.95)[0]
    assert not np.isclose(big.loss(pb, tb, leaky, 0.95)[0], l1, rtol=1e-3)


def test_qmix_mixer_is_monotonic_and_ignores_inactive_agents():
    n, samples = 5, 64
    mixer = QMixer(embed=8, hyper_embed=16)
    ks = jax.random.split(jax.random.key(0), 4)
    params = mixer.init(ks[0], jnp.zeros(n), jnp.zeros(7), jnp.ones(n))
    qs = 10 * jax.random.normal(ks[1], (samples, n))
    states = 3 * jax.random.normal(ks[2], (samples, 7))
    active = (jax.random.uniform(ks[3], (samples, n)) < 0.6).astype(jnp.float32)
    grad = jax.jit(jax.vmap(jax.grad(lambda q, s, a: mixer.apply(params, q, s, a))))(qs, states, active)
    grad = np.asarray(grad)
    assert (grad >= 0).all()
    assert (grad[np.asarray(active) == 0] == 0).all()
    assert (grad[np.asarray(active) == 1] > 0).mean() > 0.5
    # the value of an inactive agent's Q does not matter at all
    other = jnp.where(active > 0, qs, -1e3)
    apply = jax.jit(jax.vmap(lambda q, s, a: mixer.apply(params, q, s, a)))
    np.testing.assert_array_equal(apply(other, states, active), apply(qs, states, active))


@pytest.mark.parametrize("algo", ["dqn", "vdn", "qmix", "manager"])
def test_inactive_slots_get_zero_gradient(goal_batch, algo):
    cfg = {**SMALL, "agent_id": True}
    tr = make_train(learner_config("goal", algo, cfg), _goal(N))
    params, target = ({"agent": _agent_params(tr, jax.random.key(i))} for i in (1, 2))
    if tr.mixer is not None:
        for tree, i in ((params, 3), (target, 4)):
            tree["mixer"] = tr.mixer.init(jax.random.key(i), jnp.zeros(N), jnp.zeros(4 * N), jnp.ones(N))

    def loss(obs, reward):
        return tr.loss(params, target, goal_batch.replace(obs=obs, reward=reward), 0.95)[0]

    g_obs, g_rew = jax.grad(loss, argnums=(0, 1))(goal_batch.obs, goal_batch.reward)
    off = ~np.asarray(goal_batch.active)
    assert (np.asarray(g_obs)[off] == 0).all() and (np.asarray(g_rew)[off] == 0).all()
    assert (np.abs(np.asarray(g_obs)[~off]) > 0).any() and (np.abs(np.asarray(g_rew)[~off]) > 0).any()
    # and the next step of a slot that left the episode does not feed the target
    nxt = np.asarray(goal_batch.next_active)
    junk = goal_batch.replace(next_obs=jnp.where(nxt[..., None], goal_batch.next_obs, 123.0))
    np.testing.assert_allclose(tr.loss(params, target, junk, 0.95)[0], loss(goal_batch.obs, goal_batch.reward),
                               rtol=1e-6)


# ============================================================================ runner with the real trainer

TINY = {"total_steps": 1280, "learning_starts": 256, "target_update": 4, "hidden": 16}


@pytest.fixture(scope="module")
def tiny():
    """A two_step VDN trainer of 20 updates (learning from update 4), shared so its compilations are reused."""
    return make_train(learner_config("two_step", "vdn", TINY), envs_jax.make("two_step"))


@pytest.fixture(scope="module")
def tiny_one_call(tiny):
    return train_in_one_call(tiny, seed_keys(2))


def test_same_seed_gives_the_same_run_bitwise_and_other_seeds_differ(tiny, tiny_one_call):
    s1, m1 = tiny_one_call
    other = make_train(learner_config("two_step", "vdn", TINY), envs_jax.make("two_step"))  # its own compilation
    s2, m2 = train_in_one_call(other, seed_keys(2))
    _assert_tree_equal(m1, m2)
    _assert_tree_equal(s1, s2)
    s3, m3 = train_in_one_call(tiny, seed_keys(2, base_seed=2))
    assert (m1["loss"][:, -1] > 0).all()
    assert not np.array_equal(m1["loss"], m3["loss"]) and not np.array_equal(m1["loss"][0], m1["loss"][1])
    for x, y in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s3.params), strict=True):
        assert not np.array_equal(x, y)


def test_run_in_chunks_matches_one_call(tiny, tiny_one_call, tmp_path):
    s_run, m_run = run(tiny, seed_keys(2), chunk=4, out_dir=tmp_path, progress=False, checkpoint_every=2)
    s_one, m_one = tiny_one_call
    assert tiny.num_updates == 20
    for k in m_one:
        np.testing.assert_allclose(m_run[k], m_one[k], rtol=1e-5, atol=1e-7, err_msg=k)
    for k in ("episodes", "epsilon", "return"):  # no float arithmetic on learned values
        np.testing.assert_array_equal(m_run[k], m_one[k], err_msg=k)
    _assert_trees_close(s_run.params, s_one.params, rtol=1e-5, atol=1e-7)
    _assert_tree_equal(s_run.buffer, s_one.buffer)  # the same transitions were collected
    rows = (tmp_path / "metrics_seed1.jsonl").read_text().splitlines()
    assert len(rows) == 20
    assert checkpoint.latest_step(tmp_path / "checkpoints") == 20


def test_run_in_chunks_equals_one_call_bitwise(tiny, tiny_one_call):
    """Same XLA program for the updates on both paths (runner._one_call_fn vmaps init and the scan apart)."""
    s_run, m_run = run(tiny, seed_keys(2), chunk=4, out_dir=None, progress=False)
    _assert_tree_equal(m_run, tiny_one_call[1])
    _assert_tree_equal(s_run, tiny_one_call[0])


def test_resume_after_an_interrupt_ends_like_an_uninterrupted_run(tiny, tmp_path):
    keys, config = seed_keys(2), {"env": "two_step", "algo": "vdn"}
    full, cut = tmp_path / "full", tmp_path / "cut"
    s_full, m_full = run(tiny, keys, chunk=4, out_dir=full, checkpoint_every=2, progress=False, config=config)

    class Interrupt(Exception):
        pass

    def stop_after_3_chunks(done, metrics, state):
        if done == 12:
            raise Interrupt

    with pytest.raises(Interrupt):
        run(tiny, keys, chunk=4, out_dir=cut, checkpoint_every=2, progress=False, config=config,
            callback=stop_after_3_chunks)  # fmt: skip
    assert checkpoint.latest_step(cut / "checkpoints") == 8
    assert len((cut / "metrics_seed0.csv").read_text().splitlines()) == 1 + 12  # header + the rows of 3 chunks
    s_res, m_res = run(tiny, keys, chunk=4, out_dir=cut, checkpoint_every=2, progress=False, config=config,
                       resume=True)
    _assert_tree_equal(s_full, s_res)
    _assert_tree_equal(m_full, m_res)
    files = _files(full)
    assert len(files) == 4 and files == _files(cut)


def test_checkpoint_round_trip_of_the_value_state_is_bitwise(tiny, tiny_one_call, tmp_path):
    keys = seed_keys(2)
    state = tiny_one_call[0]
    checkpoint.save(tmp_path / "batched", 20, state, {"note": "x"})
    like = jax.eval_shape(jax.vmap(tiny.init), keys)
    back, meta = checkpoint.restore(tmp_path / "batched", like=like)
    assert meta == {"note": "x"}
    _assert_tree_equal(state, back)
    assert jax.dtypes.issubdtype(back.key.dtype, jax.dtypes.prng_key)
    # one seed, unbatched
    single = jax.tree.map(lambda x: x[1], state)
    checkpoint.save(tmp_path / "single", 0, single)
    back1, _ = checkpoint.restore(tmp_path / "single", like=jax.eval_shape(tiny.init, jax.random.key(9)))
    _assert_tree_equal(single, back1)
    with pytest.raises(checkpoint.CheckpointError):  # a template of another trainer is refused
        checkpoint.restore(tmp_path / "single", like=jax.eval_shape(
            make_train(learner_config("two_step", "qmix", TINY), envs_jax.make("two_step")).init, jax.random.key(0)))


def test_nan_guard_stops_a_diverging_run_naming_the_update(tmp_path):
    cfg = learner_config("two_step", "vdn", {"total_steps": 640, "learning_starts": 64, "batch_size": 16,
                                             "lr": 1e30, "max_grad_norm": 1e30, "hidden": 8})
    tr = make_train(cfg, envs_jax.make("two_step"))
    with pytest.raises(FloatingPointError, match=r"non-finite metric '\w+' = \S+ at update \d+ \(seed \d") as err:
        run(tr, seed_keys(2), chunk=2, out_dir=tmp_path, progress=False)
    msg = str(err.value)
    first, seed = (int(x) for x in re.search(r"at update (\d+) \(seed (\d+)", msg).groups())
    name = re.search(r"metric '(\w+)'", msg).group(1)
    assert 1 <= first < tr.num_updates
    assert checkpoint.latest_step(tmp_path / "checkpoints") is None  # stopped long before the end
    # the metrics files (written before the check) agree: all finite before that update, not at it
    rows = {i: [json.loads(line) for line in (tmp_path / f"metrics_seed{i}.jsonl").read_text().splitlines()]
            for i in (0, 1)}
    assert all(len(r) == first + first % 2 for r in rows.values())  # up to the end of the failing chunk of 2
    for r in rows.values():
        assert all(np.isfinite(v) for row in r[: first - 1] for v in row.values())
    assert not np.isfinite(rows[seed][first - 1][name])


def _recurrent_seq_batch(tr: ValueTrainer, first: np.ndarray, terminated: np.ndarray, seed: int = 1) -> Sequence:
    """Stored sequences ``[B, T]`` of the goal world as the rollout builds them: ``next_obs[t] = obs[t + 1]``
    unless an episode ended at ``t`` (``first[t + 1]``: ``next_obs[t]`` is that episode's last observation)."""
    rng = np.random.default_rng(seed)
    b, t = first.shape
    obs = rng.random((b, t, N, 4)).astype(np.float32)
    last = rng.random((b, t, N, 4)).astype(np.float32)
    ends = np.concatenate([first[:, 1:], np.ones((b, 1), bool)], 1)
    nxt = np.where(ends[..., None, None], last, np.roll(obs, -1, 1))
    a = tr.base.num_actions
    trans = Transition(obs=obs, action=rng.integers(0, a, (b, t, N)).astype(np.int32),
                       reward=rng.normal(size=(b, t, N)).astype(np.float32), active=np.ones((b, t, N), bool),
                       next_obs=nxt, next_active=np.ones((b, t, N), bool), next_mask=np.ones((b, t, N, a), bool),
                       terminated=terminated, first=first, state=obs.reshape(b, t, -1),
                       next_state=nxt.reshape(b, t, -1))
    h0 = jax.tree.map(lambda z: z + 0.1, tr.initial_carry((b, N)))
    return Sequence(trans=jax.tree.map(jnp.asarray, trans), h0=h0)


@pytest.mark.parametrize("cell", ["lstm"])  # the carry with two parts; GRU's one-part carry takes the same path
def test_recurrent_shifted_targets_equal_exact_ones_without_truncations_inside(cell):
    """seq_targets="shifted" bootstraps from the next stored step: the same loss and gradient as "exact" where
    episodes end only at sequence ends or by termination; a truncated episode end inside a sequence gets no loss."""
    kw = dict(algo="qmix", recurrent=cell, hidden=8, mixer_embed=4, hyper_embed=8, num_envs=2, rollout_len=5,
              buffer_size=40, batch_size=2, torso="mlp")
    exact = make_train(ValueConfig(**kw), _goal(N))
    shifted = make_train(ValueConfig(**kw, seq_targets="shifted"), _goal(N))
    params = exact.init_params(jax.random.key(3), jax.random.key(4), exact.base.reset(jax.random.key(0))[1])
    target = exact.init_params(jax.random.key(5), jax.random.key(6), exact.base.reset(jax.random.key(0))[1])
    b, t = 3, 5
    first = np.zeros((b, t), bool)
    first[:, 0] = True
    first[1, 3] = True  # an episode of sequence 1 ends at step 2 ...
    terminated = np.zeros((b, t), bool)
    terminated[1, 2] = True  # ... by termination: no bootstrap needed
    seq = _recurrent_seq_batch(exact, first, terminated)
    # compiled once each (op by op, the unrolls and losses take most of this test's time)
    unroll = {m: jax.jit(m._unroll, static_argnames=("with_next", "shifted")) for m in (exact, shifted)}
    loss = {m: jax.jit(m.loss) for m in (exact, shifted)}
    q_e, qn_e = unroll[exact](params, seq)
    q_s, qn_s = unroll[shifted](params, seq, shifted=True)
    np.testing.assert_allclose(q_s, q_e, rtol=1e-6, atol=1e-6)
    keep = np.ones((b, t), bool)
    keep[1, 2] = False  # the shifted one bootstraps that step from the next episode's first step
    np.testing.assert_allclose(np.asarray(qn_s)[keep], np.asarray(qn_e)[keep], rtol=1e-5, atol=1e-6)
    assert unroll[exact](params, seq, with_next=False)[1] is None
    zero = jax.jit(jax.grad(lambda p: shifted._unroll(p, seq, shifted=True)[1].sum()))(params)  # Q_next: no gradient
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(zero))
    for model in (exact, shifted):
        assert float(loss[model](params, target, seq, 0.9)[0]) > 0
    (l_e, _), g_e = jax.jit(jax.value_and_grad(exact.loss, has_aux=True))(params, target, seq, 0.9)
    (l_s, _), g_s = jax.jit(jax.value_and_grad(shifted.loss, has_aux=True))(params, target, seq, 0.9)
    np.testing.assert_allclose(l_s, l_e, rtol=1e-5)
    _assert_trees_close(g_s, g_e, rtol=1e-4, atol=1e-6)

    truncated = _recurrent_seq_batch(exact, first, np.zeros((b, t), bool))  # the same end, now a time limit
    l_e = float(loss[exact](params, target, truncated, 0.9)[0])
    l_s = float(loss[shifted](params, target, truncated, 0.9)[0])
    assert not np.isclose(l_s, l_e, rtol=1e-4)
    # shifted drops that step: its loss is exact's loss over the other steps (the mean of b * t - 1 squared errors)
    ok = np.ones((b, t), np.float32)
    ok[1, 2] = 0.0

    @functools.partial(jax.jit, static_argnums=0)
    def per_step(model):
        tr = truncated.trans
        q, q_next = model._unroll(params, truncated, shifted=model.config.seq_targets == "shifted")
        q_a = jnp.take_along_axis(q, tr.action[..., None], -1)[..., 0]
        best = jnp.argmax(q_next, -1)
        q_t = model._unroll(target, truncated, shifted=model.config.seq_targets == "shifted")[1]
        q_nt = jnp.take_along_axis(q_t, best[..., None], -1)[..., 0]
        act = tr.active.astype(jnp.float32)
        y = tr.reward.sum(-1) + 0.9 * model.mix(target, q_nt, tr.next_obs, tr.next_state, act)
        return (y - model.mix(params, q_a, tr.obs, tr.state, act)) ** 2

    np.testing.assert_allclose(l_s, float((per_step(exact) * ok).sum() / ok.sum()), rtol=1e-5)


# ============================================================================ bad configs


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"lr": -1}, "lr"),
        ({"lr": 0.0}, "lr"),
        ({"algo": "nope"}, "algo"),
        ({"gamma": 2}, "gamma"),
        ({"gamma": -0.1}, "gamma"),
        ({"buffer_size": 16, "batch_size": 32}, "buffer_size"),
        ({"share_params": False, "algo": "vdn"}, "share_params"),
        ({"share_params": False, "algo": "qmix"}, "share_params"),
        ({"num_envs": 0}, "num_envs"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"optimizer": "sgd"}, "optimizer"),
        ({"eps_start": 0.1, "eps_end": 0.5}, "eps_end"),
        ({"target_update": 0}, "target_update"),
        ({"eps_schedule": "cosine"}, "eps_schedule"),
        ({"optimizer": "radamw"}, "optimizer"),
        ({"anneal_lr": 1}, "anneal_lr"),
        ({"mixer_init_scale": 0.0}, "mixer_init_scale"),
        ({"mixer_init_scale": -1e-3}, "mixer_init_scale"),
        ({"mlp_layers": 0}, "mlp_layers"),
        ({"seq_targets": "next"}, "seq_targets"),
        ({"seq_targets": "shifted"}, "seq_targets"),  # recurrent="none"
        ({"agent_init": "xavier"}, "agent_init"),
        ({"agent_id_at": "input"}, "agent_id_at"),
        ({"agent_init": "orthogonal", "algo": "manager"}, "agent_init"),
        ({"agent_id_at": "obs", "algo": "dqn", "share_params": False}, "agent_id_at"),
    ],
)
def test_bad_config_values_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ValueConfig(**kwargs)


def test_learner_config_rejects_unknown_options_and_algos():
    with pytest.raises(ValueError, match="learning_rate"):
        learner_config("two_step", "qmix", {"learning_rate": 1e-3})
    with pytest.raises(ValueError, match="nope"):
        learner_config("two_step", "nope")
    with pytest.raises(ValueError, match="gamma"):
        learner_config("two_step", "qmix", {"gamma": 1.5})
    cfg = learner_config("two_step", "dqn", {"lr": 3e-3})
    assert (cfg.algo, cfg.lr, cfg.gamma, cfg.torso) == ("dqn", 3e-3, 1.0, "mlp")  # preset, then overrides
    assert learner_config("no_preset_world", "vdn") == ValueConfig(algo="vdn")


def test_bad_torso_is_refused_when_building():
    with pytest.raises(ValueError, match="torso"):
        make_train(ValueConfig(algo="dqn", torso="cnn"), envs_jax.make("two_step")).init(jax.random.key(0))


def test_trainer_counts_updates_from_the_config():
    tr = ValueTrainer(ValueConfig(num_envs=4, rollout_len=8, total_steps=1000), envs_jax.make("two_step"))
    assert (tr.steps_per_update, tr.num_updates, tr.n) == (32, 31, 2)


def test_radam_and_annealed_lr_decay_linearly_to_zero_from_the_swept_lr():
    cfg = ValueConfig(algo="vdn", optimizer="radam", anneal_lr=True, num_envs=4, rollout_len=2, total_steps=4 * 2 * 8,
                      buffer_size=64, batch_size=4, learning_starts=0, torso="mlp", hidden=8)
    tr = make_train(cfg, envs_jax.make("two_step"))
    state, metrics = jax.jit(tr.train)(jax.random.key(0), {"lr": 2e-3})
    assert np.isfinite(np.asarray(metrics["loss"])).all()
    # the lr the last update stepped with: 2e-3 * (1 - 7 / 8); the state's swept lr itself is kept
    np.testing.assert_allclose(float(get_hyperparam(state.opt, "learning_rate")), 2e-3 / 8, rtol=1e-5)
    np.testing.assert_allclose(float(state.hp["lr"]), 2e-3, rtol=1e-6)
    plain = make_train(dataclasses.replace(cfg, anneal_lr=False), envs_jax.make("two_step"))
    plain_opt = jax.jit(plain.train)(jax.random.key(0), {"lr": 2e-3})[0].opt
    np.testing.assert_allclose(float(get_hyperparam(plain_opt, "learning_rate")), 2e-3, rtol=1e-6)


def test_agent_ids_in_the_observation_and_orthogonal_agent_kernels():
    env = _goal(N)
    ts = env.reset(jax.random.key(0))[1]
    for rec in ("none", "gru"):
        tr = make_train(ValueConfig(algo="vdn", recurrent=rec, torso="mlp", hidden=16, mlp_layers=1,
                                    agent_init="orthogonal", agent_id_at="obs"), env)
        p = tr.init_params(jax.random.key(1), jax.random.key(2), ts)["agent"]["params"]
        first = p["MLP_0"]["Dense_0"]["kernel"]
        assert first.shape == (4 + N, 16)  # the observation and the one-hot id, into the first layer
        np.testing.assert_allclose(first @ first.T, np.eye(4 + N), atol=1e-5)  # orthogonal(1.0): orthonormal rows
        head = p["Dense_0"]["kernel"]
        np.testing.assert_allclose(head.T @ head, np.eye(head.shape[1]), atol=1e-5)
        assert len(p["MLP_0"]) == 1 and ("GRUCell_0" in p) == (rec == "gru")
        q = tr.q_values({"agent": {"params": p}}, ts.obs, ts.active) if rec == "none" else tr.q_step(
            {"agent": {"params": p}}, tr.initial_carry((N,)), ts.obs, jnp.asarray(True))[1]
        assert q.shape == (N, env.num_actions) and not np.allclose(q[0], q[1])  # same obs layout, other ids
    with pytest.raises(ValueError, match="agent_id_at"):
        make_train(ValueConfig(algo="dqn", agent_id_at="obs", torso="cnn"), envs_jax.make("pursuit", n_wolves=2))


def test_mixer_init_scale_and_mlp_layers():
    env = _goal(N)
    base = dict(algo="qmix", torso="mlp", hidden=16, mixer_embed=8, hyper_embed=12)
    ts = env.reset(jax.random.key(0))[1]
    flax_init = make_train(ValueConfig(**base), env).init_params(jax.random.key(1), jax.random.key(2), ts)
    small = make_train(ValueConfig(**base, mixer_init_scale=1e-3, mlp_layers=1), env)
    params = small.init_params(jax.random.key(1), jax.random.key(2), ts)
    kernels = [x for path, x in jax.tree_util.tree_flatten_with_path(params["mixer"])[0]
               if jax.tree_util.keystr(path).endswith("['kernel']")]
    assert len(kernels) == 7  # W1 and W2 hypernetworks (2 layers each), b1, V (2 layers)
    for k in kernels:  # orthogonal of scale 1e-3: the smaller side's vectors have norm 1e-3 and are orthogonal
        m = k if k.shape[0] >= k.shape[1] else k.T
        np.testing.assert_allclose(m.T @ m, 1e-6 * np.eye(m.shape[1]), atol=1e-9)
    assert jax.tree.structure(params["mixer"]) == jax.tree.structure(flax_init["mixer"])
    assert len(params["agent"]["params"]["MLP_0"]) == 1 and len(flax_init["agent"]["params"]["MLP_0"]) == 2


# ============================================================================ packaging


def test_every_imported_package_is_declared():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    declared = {re.split(r"[<>=\[ ;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in deps}
    imported = set()
    for path in (ROOT / "jaxmarl_lab").rglob("*.py"):
        for m in re.finditer(r"^\s*(?:import|from)\s+([A-Za-z_]\w*)", path.read_text(), re.M):
            imported.add(m.group(1))
    third_party = {"flashbax", "optax", "flax", "orbax", "rich", "numpy", "jax", "chex"} & imported
    names = {"orbax": "orbax-checkpoint"}
    missing = sorted(p for p in third_party if names.get(p, p) not in declared)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


@pytest.mark.parametrize(("team", "want"), [(False, 2.0), (True, 4.0)])
def test_dqn_learns_its_own_or_the_teams_summed_reward(team, want):
    """A one-shot game paying each of the 2 agents 2 whatever they play: Q is 2 on own rewards, 4 on the team's."""
    env = envs_jax.make("matrix", payoff=((2.0, 2.0), (2.0, 2.0)))
    tr = make_train(learner_config("matrix", "dqn", {"team_reward": team, "total_steps": 4_000}), env)
    state, _ = jax.jit(tr.train)(jax.random.key(0))
    q = tr.q_values(state.params, jnp.ones((1, 2, 1)), jnp.ones((1, 2), bool))
    np.testing.assert_allclose(np.asarray(q), want, atol=0.05)


def test_team_reward_is_for_dqn_only():
    with pytest.raises(ValueError, match="team_reward"):
        ValueConfig(algo="qmix", team_reward=True)


@pytest.mark.parametrize("kernel,stride", [(2, 2), (2, 1), (3, 1), (3, 2)])
def test_patch_conv_is_flaxs_same_convolution(kernel, stride):
    """The im2col convolution gives ``nn.Conv(..., padding="SAME")``'s output with the same weights."""
    import flax.linen as nn

    from jaxmarl_lab.networks.torsos import PatchConv

    x = jax.random.normal(jax.random.PRNGKey(0), (3, 7, 6, 4))
    conv = PatchConv(8, kernel, stride)
    p = conv.init(jax.random.PRNGKey(1), x)["params"]["Dense_0"]
    ref = nn.Conv(8, (kernel, kernel), strides=stride, padding="SAME").apply(
        {"params": {"kernel": p["kernel"].reshape(kernel, kernel, 4, 8), "bias": p["bias"]}}, x)
    out = conv.apply({"params": {"Dense_0": p}}, x)
    assert out.shape == ref.shape == (3, -(-7 // stride), -(-6 // stride), 8)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5)


def test_conv_torso_specs_build_the_layers_they_name():
    from jaxmarl_lab.networks.torsos import conv_layers, make_torso

    assert conv_layers("cnn:16x2s2,32x2,32x2") == ((16, 2, 2), (32, 2, 1), (32, 2, 1))  # the hole paper's Table 2
    params = make_torso("cnn:16x2s2,32x2,32x2", 128, (20, 20, 4)).init(jax.random.PRNGKey(0), jnp.zeros((20, 20, 4)))
    assert params["params"]["Dense_0"]["kernel"].shape == (10 * 10 * 32, 128)
    assert [params["params"][f"PatchConv_{i}"]["Dense_0"]["kernel"].shape for i in range(3)] == [(16, 16), (64, 32),
                                                                                                  (128, 32)]
    for bad in ("cnn:16", "cnn:16x0", "cnn:axb", "cnn:16x2s"):
        with pytest.raises(ValueError, match="FxK"):
            conv_layers(bad)


def test_mlp_torso_specs_build_the_widths_they_name_and_ppo_takes_its_own_critic_torso():
    from jaxmarl_lab.learners import make_train as make_any
    from jaxmarl_lab.learners.ppo import PPOConfig
    from jaxmarl_lab.networks.torsos import make_torso, mlp_widths

    assert mlp_widths("mlp:64,512,512,64") == (64, 512, 512, 64)  # the intersection paper's bigger policy
    params = make_torso("mlp:8,16", 99, (15, 7)).init(jax.random.PRNGKey(0), jnp.zeros((15, 7)))["params"]
    assert [params[f"Dense_{i}"]["kernel"].shape for i in range(2)] == [(105, 8), (8, 16)]
    for bad in ("mlp:", "mlp:8,0", "mlp:8,x"):
        with pytest.raises(ValueError, match="positive integer widths"):
            mlp_widths(bad)
    env = envs_jax.make("goal")
    cfg = PPOConfig(num_envs=2, rollout_len=4, minibatches=2, torso="mlp:8,16", critic_torso="mlp:4,4,4",
                    agent_id=False, total_steps=16)
    p = make_any(cfg, env).init(jax.random.key(0)).params

    def widths(net):
        mlp, head = net["params"]["MLP_0"], net["params"]["Dense_0"]
        return [mlp[f"Dense_{i}"]["kernel"].shape[1] for i in range(len(mlp))] + [head["kernel"].shape[1]]

    assert widths(p["actor"]) == [8, 16, env.num_actions] and widths(p["critic"]) == [4, 4, 4, 1]


def test_training_reports_the_ended_episodes_sums_of_the_team_return_and_the_worlds_metrics():
    """With a fixed agent count the team's return per episode is that count times the mean per-agent return;
    the hole world's conflicts and balls in the hole are summed over the ended episodes too."""
    env = envs_jax.make("hole", map_size=8, n_agents=3, n_max=3, n_balls=2, max_steps=5)
    cfg = ValueConfig(algo="dqn", num_envs=4, rollout_len=5, total_steps=200, learning_starts=20, batch_size=8,
                      torso="mlp", hidden=16)
    _, m = jax.jit(make_train(cfg, env).train)(jax.random.key(0))
    m = {k: np.asarray(v) for k, v in m.items()}
    assert {"sum/team_return", "sum/conflicts", "sum/in_hole", "sum/ball_conflicts"} <= set(m)
    assert (m["episodes"] == 4).all()  # every env ends one 5-step episode per 5-step rollout
    np.testing.assert_allclose(m["sum/team_return"] / m["episodes"], 3 * m["return"], rtol=1e-5)
    assert (m["sum/conflicts"] == m["sum/ball_conflicts"] + m["sum/hole_conflicts"]).all()

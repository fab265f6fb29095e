"""The learner contract, for every registered algorithm (``jaxmarl_lab.learners.algorithms()``) on a tiny world
whose action spec it declares it accepts: it is a :class:`~jaxmarl_lab.learners.protocol.Trainer`; training
gives finite metrics; swept hyperparameters it does not trace are refused; greedy evaluation gives finite
returns; checkpoints round-trip; ``vmap(train)`` over seeds is the single-seed runs and calls no LAPACK;
inactive slots' observations and actions change nothing; ``info.slot_dependent`` is what the parameter shapes
say; greedy acting is deterministic and keeps the carry's structure.

Worlds and configs are chosen from the learners' declared ``info`` and the config fields, never by name, so a
newly registered learner is covered by being registered.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.core import Discrete, spec_leaves
from jaxmarl_lab import checkpoint
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners import algorithms, config_class, make_train
from jaxmarl_lab.learners.protocol import LearnerInfo, Trainer, spec_kind

N = 3  # agent slots of the tiny worlds; at most N - 1 agents, so some slot is always inactive
EPISODES = 3
TOL = {"rtol": 1e-5, "atol": 1e-6}

# tiny worlds with n slots, most general action spec first: a learner gets the first it accepts
WORLDS = {
    "reach (mixed)": lambda n: envs_jax.make("reach", n_agents=(1, n - 1), n_max=n, max_steps=6),
    "reach (box)": lambda n: envs_jax.make("reach", n_agents=(1, n - 1), n_max=n, max_steps=6, continuous_only=True),
    "signal": lambda n: envs_jax.make("signal", n_agents=(1, n - 1), n_max=n, max_steps=4),
}
# tiny sizes for whichever of these fields a learner's config has: 3 updates of 2 envs x 4 steps
TINY = dict(num_envs=2, rollout_len=4, total_steps=24, buffer_size=64, batch_size=4, learning_starts=8, grad_steps=1,
            hidden=8, critic_hidden=8, mixer_embed=8, hyper_embed=8, code=4, epochs=1, minibatches=2,
            target_update=2, eps_steps=16, eps_start=0.5, eps_end=0.1, torso="mlp", group_size=2, max_groups=2,
            group_interval=2)
def _compile(fn, *args):
    """``jax.jit(fn)`` compiled for ``args`` (the suite compiles for compile speed: tests/conftest.py)."""
    return jax.jit(fn).lower(*args).compile()


def _tiny(algo: str, **extra) -> dict:
    fields = {f.name for f in dataclasses.fields(config_class(algo))}
    return {k: v for k, v in {**TINY, **extra}.items() if k in fields}


def _build(algo: str, n: int = N, **extra):
    """``(world name, env, trainer)``: the first world of :data:`WORLDS` whose action spec the learner accepts.
    A learner may refuse a world when it is built (``ValueError``): then its ``info`` must not list that kind."""
    refused, found = [], None
    for name, make in WORLDS.items():
        env = make(n)
        try:
            tr = make_train(learner_config(name.split()[0], algo, _tiny(algo, **extra)), env)
        except ValueError:
            refused.append(spec_kind(env.action_spec))
            continue
        if found is None and tr.info.accepts(env.action_spec):
            found = name, env, tr
    assert found is not None, f"{algo}: no tiny world has an action spec it accepts"
    assert not set(refused) & found[2].info.action_specs, f"{algo} refused worlds of kinds it declares: {refused}"
    return found


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(tree)]


def _close(a, b, **tol) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_allclose(x, y, **(tol or TOL))


@pytest.fixture(scope="module", params=algorithms())
def learner(request):
    """One algorithm's world and trainer, its compiled ``init`` and ``update``, and the single-seed runs
    (``init`` then ``num_updates`` updates) of two seeds."""
    algo = request.param
    world, env, tr = _build(algo)
    keys = jax.random.split(jax.random.key(7), 2)
    init = _compile(tr.init, keys[0])
    update = _compile(tr.update, init(keys[0]))
    runs = []
    for k in keys:
        state, metrics = init(k), []
        for _ in range(tr.num_updates):
            state, m = update(state)
            metrics.append(m)
        runs.append((state, jax.tree.map(lambda *x: np.stack(x), *metrics)))
    return dict(algo=algo, world=world, env=env, trainer=tr, keys=keys, update=update, runs=runs)


def test_it_is_a_trainer_with_declared_info(learner):
    tr, env = learner["trainer"], learner["env"]
    assert isinstance(tr, Trainer)
    assert isinstance(tr.info, LearnerInfo) and tr.info == tr.info  # declared, not probed: stable
    assert tr.info.accepts(env.action_spec)
    assert (tr.initial_carry((2, N)) is not None) == tr.info.recurrent
    assert tr.num_updates == 3 and tr.steps_per_update == 8


def test_a_hyperparameter_it_does_not_trace_is_refused(learner):
    with pytest.raises(ValueError, match="not_a_hyperparameter"):
        learner["trainer"].init(jax.random.key(0), {"lr": 1e-3, "not_a_hyperparameter": 0.5})


def test_training_gives_finite_metrics(learner):
    tr = learner["trainer"]
    for state, metrics in learner["runs"]:
        assert hasattr(state, "params") and {"return", "episodes", "sum/team_return"} <= set(metrics)
        for k, v in metrics.items():
            assert np.shape(v) == (tr.num_updates,), k
            assert np.isfinite(np.asarray(v)).all(), k
        assert all(np.isfinite(x).all() for x in _leaves(state.params) if x.dtype.kind == "f")
    assert any(not np.allclose(a, b) for a, b in zip(_leaves(learner["runs"][0][0].params),
                                                     _leaves(learner["runs"][1][0].params), strict=True))


def test_greedy_evaluation_gives_finite_returns(learner):
    tr, env = learner["trainer"], learner["env"]
    params = learner["runs"][0][0].params
    ret = np.asarray(_compile(lambda p, k: tr.greedy_returns(p, k, EPISODES, env), params, jax.random.key(1))(
        params, jax.random.key(1)))
    assert ret.shape == (EPISODES,) and np.isfinite(ret).all()


def test_checkpoints_round_trip(learner, tmp_path):
    state = learner["runs"][0][0]
    checkpoint.save(tmp_path, 3, state, {"algo": learner["algo"]})
    back, meta = checkpoint.restore(tmp_path, like=state)
    assert meta == {"algo": learner["algo"]}
    assert jax.tree.structure(back) == jax.tree.structure(state)
    for x, y in zip(_leaves(back), _leaves(state), strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def test_vmap_over_seeds_is_the_single_seed_runs(learner):
    """``vmap(train)`` gives the single-seed runs, and its program calls no LAPACK: a batched LAPACK custom call
    (flax's QR-based orthogonal initialiser under ``vmap`` over seeds) can deadlock XLA:CPU's thread pool
    (:mod:`jaxmarl_lab.networks.init`). tests/test_no_lapack.py checks the recurrent variants."""
    keys = learner["keys"]
    lowered = jax.jit(jax.vmap(learner["trainer"].train)).lower(keys)
    text = lowered.as_text().lower()
    assert "lapack" not in text and "geqrf" not in text
    states, metrics = lowered.compile()(keys)
    for i, (state, m) in enumerate(learner["runs"]):
        _close(jax.tree.map(lambda x, i=i: x[i], metrics), m)
        _close(jax.tree.map(lambda x, i=i: x[i], states.params), state.params)


def _is_step(node) -> bool:
    return dataclasses.is_dataclass(node) and hasattr(node, "obs") and hasattr(node, "active")


def _scramble(tree, key: jax.Array, num_actions: int):
    """``tree`` with the observations (and next observations, integer actions) of inactive slots replaced by
    noise, in every node with ``obs`` and ``active`` fields (time steps, stored transitions)."""
    keys = iter(jax.random.split(key, 64))

    def noise(x, active):
        off = ~active.reshape(active.shape + (1,) * (x.ndim - active.ndim))
        if jnp.issubdtype(x.dtype, jnp.integer):
            junk = jax.random.randint(next(keys), x.shape, 0, 256 if x.dtype == jnp.uint8 else num_actions)
        else:
            junk = 2.0 * jax.random.normal(next(keys), x.shape)
        return jnp.where(off, junk.astype(x.dtype), x)

    def fix(node):
        if not _is_step(node):
            return node
        new = {"obs": noise(node.obs, node.active)}
        if getattr(node, "next_obs", None) is not None:
            new["next_obs"] = noise(node.next_obs, node.next_active)
        action = getattr(node, "action", None)
        if isinstance(action, jax.Array) and jnp.issubdtype(action.dtype, jnp.integer):
            new["action"] = noise(action, node.active)
        return node.replace(**new)

    return jax.tree.map(fix, tree, is_leaf=_is_step)


def test_inactive_slots_change_nothing(learner):
    env = learner["env"]
    state = learner["runs"][0][0]  # after 3 updates: stored transitions, learning on
    scrambled = _scramble(state, jax.random.key(3), env.num_actions)
    changed = [not np.array_equal(a, b) for a, b in zip(_leaves(state), _leaves(scrambled), strict=True)]
    assert any(changed)  # some inactive slot was scrambled
    update = learner["update"]
    (s1, m1), (s2, m2) = update(state), update(scrambled)
    assert float(m1["loss"]) != 0.0  # it learned in this update
    _close(m1, m2, rtol=1e-6, atol=1e-7)
    _close(s1.params, s2.params, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("agent_id", [None, False])
def test_slot_dependence_is_what_the_parameter_shapes_say(learner, agent_id):
    algo = learner["algo"]
    if agent_id is None:  # the config as built
        trainers = [learner["trainer"], _build(algo, N + 1)[2]]
    elif "agent_id" in {f.name for f in dataclasses.fields(config_class(algo))}:
        trainers = [_build(algo, n, agent_id=False)[2] for n in (N, N + 1)]
    else:
        pytest.skip(f"{algo}'s config has no agent_id")
    shapes = [[(x.shape, x.dtype) for x in jax.tree.leaves(jax.eval_shape(t.init, jax.random.key(0)).params)]
              for t in trainers]
    assert trainers[0].info == trainers[1].info
    assert trainers[0].info.slot_dependent == (shapes[0] != shapes[1])


def test_greedy_acting_is_deterministic_and_keeps_the_carry(learner):
    tr, env = learner["trainer"], learner["env"]
    state = learner["runs"][0][0]
    ts, params = state.ts, state.params
    carry = tr.initial_carry(ts.active.shape)
    first = jnp.ones(ts.active.shape[:-1], bool)

    def acts(params, ts, carry, first, k1, k2):
        return (tr.act(params, ts, k1, carry, first, greedy=True), tr.act(params, ts, k2, carry, first, greedy=True),
                tr.act(params, ts, k1, greedy=True),  # carry None: initial_carry; first: all True
                tr.act(params, ts, k1, carry, first))  # exploring / sampling
    args = (params, ts, carry, first, jax.random.key(1), jax.random.key(2))
    (a1, c1), (a2, c2), (a3, c3), (a4, c4) = _compile(acts, *args)(*args)
    _close(a1, a2, rtol=0, atol=0)
    _close(a1, a3, rtol=0, atol=0)
    like = [(x.shape, x.dtype) for x in jax.tree.leaves(carry)]
    for a, c in ((a1, c1), (a2, c2), (a3, c3), (a4, c4)):
        assert jax.tree.structure(c) == jax.tree.structure(carry)
        assert [(x.shape, x.dtype) for x in jax.tree.leaves(c)] == like
        assert jax.tree.structure(a) == jax.tree.structure(a1)
        # legal: the one discrete leaf follows the action mask, boxes their bounds
        for spec, x in zip(spec_leaves(env.action_spec), jax.tree.leaves(a), strict=True):
            x = np.asarray(x)
            if isinstance(spec, Discrete):
                assert np.take_along_axis(np.asarray(ts.action_mask), x[..., None], -1).all()
            else:
                assert (x >= spec.low).all() and (x <= spec.high).all()

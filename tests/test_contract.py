"""The environment protocol, checked on every registered world (``envs_jax.list_envs()``).

A new world is picked up automatically, with nothing to add here: it is built with its ``small``
overrides (a small, fast version with inactive slots) plus ``max_steps=5`` (every world is expected
to accept ``max_steps``); a world with a variable agent count must show it across a batch; a world
that declares ``ends_early = False`` must end its episodes only by truncation; one that declares
``random_start = False`` (every episode starts in the same state, the key changes nothing) turns
"another key, another episode" into "another key, the same episode". ``VARIANTS`` adds further
configurations of a world, checked like worlds of their own.

The world metadata of :class:`envs_jax.core.Env` (``max_steps``, ``agent_range``,
``obs_channels``, ``pos_extent``, ``optimal_return``) is checked against episodes of the world.

Random actions come from the conftest sampler for discrete worlds and from the world's
action spec (``envs_jax.core.sample_actions``) for continuous and mixed ones.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import AutoReset, EpisodeStats
from envs_jax.core import Box, Discrete, Env, action_shapes, mask_size, spec_leaves, validate

MAX_STEPS = 5
VARIANTS = {"reach-continuous": ("reach", dict(continuous_only=True)),
            "pursuit-sheep": ("pursuit", dict(learner_team="sheep"))}
BATCH = 64


def build(name, **extra):
    base, variant = VARIANTS.get(name, (name, {}))
    small = type(envs_jax.make(base)).small
    return envs_jax.make(base, **{**small, **variant, "max_steps": MAX_STEPS, **extra})


def spec_sampler(env, sample_actions):
    """``f(key, mask)``: random valid actions (the conftest sampler for discrete worlds)."""
    spec = env.action_spec
    if isinstance(spec, Discrete):
        return sample_actions
    return lambda key, mask: envs_jax.core.sample_actions(spec, key, env.n_max, mask)


def zero_actions(env):
    """All-zero actions of the world's spec (``int32 [n_max]`` zeros for discrete worlds)."""
    if isinstance(env.action_spec, Discrete):
        return jnp.zeros(env.n_max, jnp.int32)
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), action_shapes(env.action_spec, env.n_max))


@pytest.fixture(scope="module", params=[*envs_jax.list_envs(), *VARIANTS])
def world(request, sample_actions):
    """The world's jitted programs. Each step function compiles once, whatever the actions: the ``act_*``
    steps (random valid actions from a mask) call the sampler's program and then the step's."""
    env = build(request.param)
    sample = jax.jit(spec_sampler(env, sample_actions))

    def act(step):
        def f(key, state, mask):
            k_act, k_step = jax.random.split(key)
            return step(k_step, state, sample(k_act, mask))
        return f

    auto = AutoReset(env, final=True)
    stats = EpisodeStats(AutoReset(env))
    step, auto_step, stats_step = (jax.jit(w.step) for w in (env, auto, stats))
    return SimpleNamespace(
        name=VARIANTS.get(request.param, (request.param,))[0], env=env, sample=sample,
        reset=jax.jit(env.reset), step=step, act_step=act(step), vreset=jax.jit(jax.vmap(env.reset)),
        auto_step=auto_step, auto_vstep=jax.jit(jax.vmap(auto.step)), auto_act=act(auto_step),
        stats=stats, stats_reset=jax.jit(stats.reset), stats_step=act(stats_step),
    )


def rollout(reset, act_step, key, n):
    k0, *ks = jax.random.split(key, n + 1)
    state, ts = reset(k0)
    out = [(state, ts)]
    for k in ks:
        state, ts = act_step(k, state, ts.action_mask)
        out.append((state, ts))
    return out


def counter(state):
    """The world's step counter if it has one (``state.t`` or ``state.world.t``)."""
    for path in (("world", "t"), ("t",), ("inner", "world", "t"), ("inner", "t")):
        x = state
        try:
            for p in path:
                x = getattr(x, p)
            return int(x)
        except AttributeError:
            continue
    return None


def inactive_batch(world):
    """A reset with some inactive slots (skips for worlds that always fill every slot)."""
    keys = jax.random.split(jax.random.PRNGKey(7), BATCH)
    _, ts = world.vreset(keys)
    counts = np.asarray(ts.active).sum(1)
    if counts.min() == world.env.n_max:
        pytest.skip(f"{world.name}: every slot active in {BATCH} resets")
    return keys[int(np.argmin(counts))]


# ----------------------------------------------------------------------------- spaces
def check_timestep(env, ts):
    assert ts.obs.shape == (env.n_max, *env.obs_shape)
    assert ts.obs.dtype == np.dtype(env.obs_dtype)
    assert ts.reward.shape == (env.n_max,) and ts.reward.dtype == jnp.float32
    assert ts.active.shape == (env.n_max,) and ts.active.dtype == jnp.bool_
    assert ts.action_mask.shape == (env.n_max, env.num_actions) and ts.action_mask.dtype == jnp.bool_
    assert ts.terminated.shape == () and ts.terminated.dtype == jnp.bool_
    assert ts.truncated.shape == () and ts.truncated.dtype == jnp.bool_
    if env.state_shape is None:
        assert ts.state is None
    else:
        assert ts.state.shape == tuple(env.state_shape)
    if ts.pos is not None:  # positions in [0, 1], zero for inactive slots
        assert ts.pos.shape == (env.n_max, 2) and ts.pos.dtype == jnp.float32
        assert ((ts.pos >= 0) & (ts.pos <= 1)).all() and (ts.pos[~ts.active] == 0).all()


def test_shapes_and_dtypes(world):
    env = world.env
    assert isinstance(env.obs_shape, tuple) and all(isinstance(d, int) for d in env.obs_shape)
    assert env.n_max >= 1 and env.num_actions >= 1
    state, ts = world.reset(jax.random.PRNGKey(0))
    check_timestep(env, ts)
    assert ts.active.any() and ts.action_mask[ts.active].any(1).all()
    assert not ts.terminated and not ts.truncated and (ts.reward == 0).all()
    state2, ts2 = world.step(jax.random.PRNGKey(1), state, zero_actions(env))
    check_timestep(env, ts2)
    # reset and step return the same pytree structure (so lax.scan can carry them)
    spec = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)
    assert spec(ts2) == spec(ts) and spec(state2) == spec(state)
    assert spec(env.info_spec()) == spec(ts2.info)


def _row(tree, i: int):
    """Row ``i`` of a batched pytree, as numpy (indexing on the host compiles nothing)."""
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def test_vmap_matches_single(world, tree_equal):
    """vmap(reset) and vmap(step) give each env's own reset and step (the step is AutoReset's: the world's
    step, and a reset wherever an episode ended)."""
    keys = jax.random.split(jax.random.PRNGKey(1), BATCH)
    states, ts = world.vreset(keys)
    assert ts.obs.shape == (BATCH, world.env.n_max, *world.env.obs_shape)
    acts = jax.vmap(world.sample)(jax.random.split(jax.random.PRNGKey(2), BATCH), ts.action_mask)
    skeys = jax.random.split(jax.random.PRNGKey(3), BATCH)
    states2, ts2 = world.auto_vstep(skeys, states, acts)
    check_timestep(world.env, _row(ts2, 0))
    for i in range(3):
        s1, t1 = world.reset(keys[i])
        assert tree_equal((s1, t1), _row((states, ts), i))
        s2, t2 = world.auto_step(skeys[i], s1, _row(acts, i))
        assert tree_equal((s2, t2), _row((states2, ts2), i))


def test_autoreset_vmap_matches_single(world, tree_equal):
    """Under vmap, AutoReset.step resets exactly the episodes of the batch that ended."""
    env, step1, vstep, sample_actions = world.env, world.auto_step, world.auto_vstep, world.sample
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    # stagger the episodes: env i has already done i steps, so they end at different batch steps
    singles = []
    for i in range(4):
        s, t = world.reset(keys[i])
        for k in range(i):
            s, t = step1(jax.random.PRNGKey(50 + k), s, zero_actions(env))
        singles.append((s, t))
    states = jax.tree.map(lambda *x: jnp.stack(x), *[s for s, _ in singles])
    dones = []
    for k in range(MAX_STEPS + 1):
        masks = jnp.stack([t.action_mask for _, t in singles])
        acts = jax.vmap(sample_actions)(jax.random.split(jax.random.PRNGKey(200 + k), 4), masks)
        skeys = jax.random.split(jax.random.PRNGKey(300 + k), 4)
        states, ts = vstep(skeys, states, acts)
        singles = [step1(skeys[i], singles[i][0], _row(acts, i)) for i in range(4)]
        for i in range(4):
            assert tree_equal(singles[i], _row((states, ts), i)), (k, i)
        dones.append(np.asarray(ts.done).tolist())
    if not world.env.ends_early:
        assert dones == [[k + i + 1 == MAX_STEPS for i in range(4)] for k in range(MAX_STEPS + 1)]


# ----------------------------------------------------------------------------- inactive slots
def test_inactive_slots(world, tree_equal):
    env = world.env
    key = inactive_batch(world)
    steps = rollout(world.reset, world.act_step, key, 4)
    never = ~np.any([np.asarray(ts.active) for _, ts in steps], axis=0)
    assert never.any()
    noop = None
    for _, ts in steps:
        assert (np.asarray(ts.obs)[never] == 0).all()
        assert (np.asarray(ts.reward)[never] == 0).all()
        mask = np.asarray(ts.action_mask)[never]
        assert (mask.sum(1) == 1).all()  # only the no-op is allowed
        idx = set(np.argmax(mask, 1).tolist())
        assert len(idx) == 1 and (noop is None or idx == {noop})
        noop = idx.pop()
    # actions of inactive slots are ignored: same next state whatever they pick
    if not isinstance(env.action_spec, Discrete):
        check_inactive_actions_ignored(world, steps, never, noop, tree_equal)
        return
    rng = np.random.default_rng(0)
    for k, (state, _) in enumerate(steps[:3]):
        base = np.asarray(jax.random.randint(jax.random.PRNGKey(k), (env.n_max,), 0, env.num_actions))
        a1, a2 = base.copy(), base.copy()
        a1[never] = noop
        a2[never] = rng.integers(0, env.num_actions, never.sum())
        a2[np.flatnonzero(never)[0]] = env.num_actions - 1
        skey = jax.random.PRNGKey(40 + k)
        out1 = world.step(skey, state, jnp.asarray(a1, jnp.int32))
        out2 = world.step(skey, state, jnp.asarray(a2, jnp.int32))
        assert tree_equal(out1, out2), k



def check_inactive_actions_ignored(world, steps, never, noop, tree_equal):
    """Continuous/mixed worlds: inactive slots' actions (no-op vs. anything, out of bounds too) change nothing."""
    env, spec = world.env, world.env.action_spec
    leaves, tree = jax.tree.flatten(spec)
    for k, (state, _) in enumerate(steps[:3]):
        base = jax.tree.leaves(envs_jax.core.sample_actions(spec, jax.random.PRNGKey(k), env.n_max))
        a1, a2 = [], []
        for leaf, x, key in zip(leaves, base, jax.random.split(jax.random.PRNGKey(60 + k), len(leaves)), strict=True):
            slot = jnp.asarray(never).reshape(-1, *[1] * (x.ndim - 1))
            if isinstance(leaf, Discrete):
                calm = jnp.full_like(x, noop)
                wild = jax.random.randint(key, x.shape, 0, leaf.n).at[np.flatnonzero(never)[0]].set(leaf.n - 1)
            else:
                span = leaf.high - leaf.low
                calm = jnp.zeros_like(x)
                wild = jax.random.uniform(key, x.shape, x.dtype, leaf.low - span, leaf.high + span)
            a1.append(jnp.where(slot, calm, x))
            a2.append(jnp.where(slot, wild, x))
        a1, a2 = jax.tree.unflatten(tree, a1), jax.tree.unflatten(tree, a2)
        assert not tree_equal(a1, a2)
        skey = jax.random.PRNGKey(40 + k)
        assert tree_equal(world.step(skey, state, a1), world.step(skey, state, a2)), k


def test_agent_counts_vary_across_a_batch(world):
    _, ts = world.vreset(jax.random.split(jax.random.PRNGKey(5), BATCH))
    counts = np.asarray(ts.active).sum(1)
    lo, hi = world.env.agent_range
    assert counts.min() >= lo and counts.max() <= hi
    if lo < hi:
        assert len(set(counts.tolist())) > 1
        assert counts.min() < hi and counts.max() > lo
    # the active slots are the first ones of each team (no holes in the agent axis)
    act = np.asarray(ts.active)
    assert (np.sort(act, axis=1)[:, ::-1] == act).all()


# ----------------------------------------------------------------------------- determinism
def test_same_key_same_episode(world, tree_equal):
    a = rollout(world.reset, world.act_step, jax.random.PRNGKey(21), 6)
    b = rollout(world.reset, world.act_step, jax.random.PRNGKey(21), 6)
    assert tree_equal(a, b)
    if not world.env.random_start:  # the key changes nothing: same start, same step for the same actions
        state, _ = a[0]
        assert tree_equal(a[0], world.reset(jax.random.PRNGKey(22)))
        acts = jnp.ones(world.env.n_max, jnp.int32)
        assert tree_equal(world.step(jax.random.PRNGKey(1), state, acts),
                          world.step(jax.random.PRNGKey(2), state, acts))
        return
    c = rollout(world.reset, world.act_step, jax.random.PRNGKey(22), 6)
    assert not tree_equal([ts.obs for _, ts in a], [ts.obs for _, ts in c])
    assert not np.array_equal(np.asarray(a[0][1].obs), np.asarray(c[0][1].obs))


# ----------------------------------------------------------------------------- episode ends
def test_truncation_and_termination(world):
    steps = rollout(world.reset, world.act_step, jax.random.PRNGKey(31), MAX_STEPS + 2)
    for t, (_, ts) in enumerate(steps):
        assert not (bool(ts.terminated) and bool(ts.truncated))
        if not world.env.ends_early:
            assert not bool(ts.terminated), t
            assert bool(ts.truncated) == (t >= MAX_STEPS), t


def test_autoreset_restarts_every_max_steps(world):
    steps = rollout(world.reset, world.auto_act, jax.random.PRNGKey(41), 3 * MAX_STEPS + 1)[1:]
    done = [bool(ts.done) for _, ts in steps]
    if not world.env.ends_early:
        assert done == [(k + 1) % MAX_STEPS == 0 for k in range(len(steps))]
    t = [counter(state) for state, _ in steps]
    if t[0] is not None:  # the world's step counter starts again at every reset
        assert [tk == 0 for tk in t] == done
        if not world.env.ends_early:
            assert t == [(k + 1) % MAX_STEPS for k in range(len(steps))]
    for _, ts in steps:
        final = np.asarray(ts.info["final"].obs)
        if bool(ts.done):  # the next episode's first observation is not the last one
            assert final.shape == ts.obs.shape and not np.array_equal(final, np.asarray(ts.obs))
        else:
            np.testing.assert_array_equal(final, np.asarray(ts.obs))


def test_autoreset_draws_a_new_episode(world):
    steps = rollout(world.reset, world.auto_act, jax.random.PRNGKey(43), 2 * MAX_STEPS)
    starts = [np.asarray(ts.obs) for _, ts in steps[1:] if bool(ts.done)]
    assert starts
    if not world.env.random_start:
        np.testing.assert_array_equal(np.asarray(steps[0][1].obs), starts[0])
    else:
        assert not np.array_equal(np.asarray(steps[0][1].obs), starts[0])


def test_episode_stats(world):
    env = world.env
    key = jax.random.PRNGKey(51)
    k0, *ks = jax.random.split(key, 2 * MAX_STEPS + 1)
    state, ts = world.stats_reset(k0)
    ep = ts.info["episode"]
    assert not bool(ep["done"]) and int(ep["length"]) == 0
    returns = np.zeros(env.n_max, np.float64)
    present = np.asarray(ts.active).copy()
    metrics = {k: 0.0 for k, v in ts.info.items() if k != "episode" and np.ndim(v) == 0}
    reports = 0
    for sk in ks:
        state, ts = world.stats_step(sk, state, ts.action_mask)
        returns += np.asarray(ts.reward)
        for m in metrics:
            metrics[m] += float(ts.info[m])
        ep = jax.tree.map(np.asarray, ts.info["episode"])
        if not bool(ts.done):
            assert not ep["done"]
            present |= np.asarray(ts.active)
            continue
        reports += 1
        assert ep["done"]
        if not world.env.ends_early:
            assert int(ep["length"]) == MAX_STEPS
        np.testing.assert_allclose(ep["return"], returns, rtol=1e-5, atol=1e-5)
        assert int(ep["n_agents"]) == present.sum()
        expect = returns[present].sum() / present.sum()
        assert float(ep["mean_return"]) == pytest.approx(expect, rel=1e-5, abs=1e-5)
        assert (returns[~present] == 0).all()
        for m, v in metrics.items():
            assert float(ep[m]) == pytest.approx(v, rel=1e-5, abs=1e-5), m
        returns[:] = 0
        present = np.asarray(ts.active).copy()
        metrics = dict.fromkeys(metrics, 0.0)
    if not world.env.ends_early:
        assert reports == 2


# ----------------------------------------------------------------------------- action specs
def test_action_spec(world):
    """The spec is valid, sizes the action mask, and validate accepts its samples and rejects misfits."""
    env = world.env
    spec = env.action_spec
    leaves = spec_leaves(spec)
    assert mask_size(spec) == env.num_actions
    if isinstance(spec, Discrete):
        assert spec == Discrete(env.num_actions)
    assert spec == env.action_spec  # a fixed description, not rebuilt differently per call
    _, ts = world.reset(jax.random.PRNGKey(0))
    acts = world.sample(jax.random.PRNGKey(1), ts.action_mask)
    validate(spec, acts, env.n_max)
    validate(spec, zero_actions(env), env.n_max)
    shapes = action_shapes(spec, env.n_max)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), acts) == jax.tree.map(lambda s: (s.shape, s.dtype), shapes)
    for i, leaf in enumerate(leaves):
        def swap(fn, i=i):
            flat, tree = jax.tree.flatten(acts)
            return jax.tree.unflatten(tree, [fn(x) if j == i else x for j, x in enumerate(flat)])

        with pytest.raises(ValueError, match="shape"):
            validate(spec, swap(lambda x: jnp.concatenate([x, x[:1]])), env.n_max)  # one slot too many
        with pytest.raises(ValueError, match="dtype"):
            validate(spec, swap(lambda x, leaf=leaf: x.astype(jnp.float32 if isinstance(leaf, Discrete)
                                                              else jnp.int32)), env.n_max)
        bad = env.num_actions if isinstance(leaf, Discrete) else jnp.nan
        with pytest.raises(ValueError, match="lie in|finite"):
            validate(spec, swap(lambda x, bad=bad: x.at[0].set(bad)), env.n_max)
        if isinstance(leaf, Box):
            assert ((np.asarray(jax.tree.leaves(acts)[i]) >= leaf.low) & (np.asarray(jax.tree.leaves(acts)[i])
                                                                          <= leaf.high)).all()
    with pytest.raises(ValueError, match="structure"):
        validate(spec, [acts], env.n_max)
    jax.jit(lambda a: validate(spec, a, env.n_max))(acts)  # traced: the static checks pass, values unchecked


# ----------------------------------------------------------------------------- wrappers
@pytest.mark.parametrize("attr", [
    "n_max", "obs_shape", "num_actions", "action_spec", "obs_dtype", "state_shape",
    "obs_scale", "name", "max_steps", "agent_range", "obs_channels", "pos_extent",
])
def test_wrappers_forward_the_spaces(world, attr):
    env = world.env
    for w in (AutoReset(env), EpisodeStats(AutoReset(env))):
        assert getattr(w, attr) == getattr(env, attr), (type(w).__name__, attr)


# ----------------------------------------------------------------------------- metadata
def test_max_steps_is_the_truncation_step(world):
    env = world.env
    assert env.max_steps == MAX_STEPS  # every world takes the option; None is for worlds without a time limit
    steps = rollout(world.reset, world.act_step, jax.random.PRNGKey(61), MAX_STEPS + 1)[1:]
    end = next(t for t, (_, ts) in enumerate(steps, 1) if bool(ts.done))  # an episode ends by max_steps
    assert end <= env.max_steps
    _, ts = steps[end - 1]
    assert bool(ts.truncated) == (end == env.max_steps and not bool(ts.terminated))
    if not world.env.ends_early:
        assert end == env.max_steps and bool(ts.truncated)


def test_agent_range_bounds_the_active_count(world):
    env = world.env
    lo, hi = env.agent_range
    assert all(isinstance(v, int) for v in (lo, hi)) and 1 <= lo <= hi <= env.n_max
    _, ts = world.vreset(jax.random.split(jax.random.PRNGKey(63), BATCH))
    counts = np.asarray(ts.active).sum(1)
    assert counts.min() == lo and counts.max() == hi


def test_obs_channels_name_the_last_axis(world):
    env = world.env
    names = env.obs_channels
    assert isinstance(names, tuple) and all(isinstance(c, str) and c for c in names)
    assert len(set(names)) == len(names)
    if names:
        assert len(names) == env.obs_shape[-1]
    for i, c in enumerate(names):
        assert env.channel(c) == i
    with pytest.raises(ValueError, match="no observation channel"):
        env.channel("no such channel")


def test_pos_extent_goes_with_positions(world):
    _, ts = world.reset(jax.random.PRNGKey(0))
    extent = world.env.pos_extent
    if ts.pos is None:
        assert extent is None
    else:
        assert isinstance(extent, float) and extent > 0


def test_optimal_return_is_known_or_documented_unknown(world):
    """A world either computes its optimum (a float32 scalar no random episode beats) or says it does not know it."""
    env = world.env
    if type(env).optimal_return is Env.optimal_return:
        with pytest.raises(NotImplementedError):
            env.optimal_return(world.reset(jax.random.PRNGKey(65))[0])
        doc = sys.modules[type(env).__module__].__doc__ or ""
        assert "optimal return is not known" in " ".join(doc.split()), "document the unknown optimum"
        return
    state, ts = jax.jit(jax.vmap(world.stats.reset))(jax.random.split(jax.random.PRNGKey(65), BATCH))
    best = np.asarray(jax.jit(jax.vmap(world.stats.optimal_return))(state))  # wrappers forward it
    assert best.shape == (BATCH,) and best.dtype == np.float32 and np.isfinite(best).all()
    np.testing.assert_array_equal(best, np.asarray(jax.jit(jax.vmap(env.optimal_return))(state.inner)))
    step = jax.jit(jax.vmap(world.stats_step))
    got = np.full(BATCH, np.nan)
    for k in range(MAX_STEPS):
        state, ts = step(jax.random.split(jax.random.PRNGKey(70 + k), BATCH), state, ts.action_mask)
        ep = jax.tree.map(np.asarray, ts.info["episode"])
        got = np.where(np.isnan(got) & ep["done"], ep["mean_return"], got)
    assert not np.isnan(got).any()  # every episode ended within max_steps
    assert (got <= best + 1e-5).all()

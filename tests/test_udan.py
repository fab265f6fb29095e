"""GCTDE-UDAN: permutation equivariance, padding invariance, groups and bridges, the mixer's
monotonicity, group mixing and the leader loss by hand, and learning where communication is required."""

from __future__ import annotations

import functools
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax import AutoReset, EpisodeStats
from jaxmarl_lab.learners import make_train
from jaxmarl_lab.learners.losses import greedy_next
from jaxmarl_lab.learners.udan import UDANConfig, leader_loss, minmax
from jaxmarl_lab.learners.value import Sequence, Transition, ValueConfig, shifted_ok
from jaxmarl_lab.networks.udan import (
    StatelessMixer,
    UDANNet,
    make_groups,
    nearest,
    still_valid,
    talk,
    with_singletons,
)
from jaxmarl_lab.sweep import seed_keys

SMALL = dict(num_envs=4, rollout_len=2, total_steps=64, buffer_size=64, batch_size=4, learning_starts=8,
             torso="mlp", hidden=16, code=8)


def trainer(n_max: int, **kw):
    cfg = UDANConfig(**{**SMALL, **kw})
    return make_train(cfg, envs_jax.make("signal", n_agents=(1, n_max), n_max=n_max))


def step_inputs(key, n, n_live, obs_dim=3):
    k1, k2 = jax.random.split(key)
    active = jnp.arange(n) < n_live
    obs = jnp.where(active[:, None], jax.random.uniform(k1, (n, obs_dim)), 0.0)
    pos = jnp.where(active[:, None], jax.random.uniform(k2, (n, 2)), 0.0)
    return SimpleNamespace(obs=obs, pos=pos, active=active)


def init_params(tr, a: int, b: int, ts):
    """``tr.init_params`` from ``key(a)``, ``key(b)`` as one program (op by op, the initialisation takes longer
    than its compile)."""
    return jax.jit(lambda ka, kb: tr.init_params(ka, kb, ts))(jax.random.key(a), jax.random.key(b))


def forward(tr, params, ts):
    """One jitted step of ``tr`` from fresh carries (compiled once per trainer and shapes: the eager ops, one by
    one, take longer than the compile)."""
    return _forward(tr)(params, ts.obs, ts.pos, ts.active)


@functools.cache
def _forward(tr):
    return jax.jit(lambda params, obs, pos, active: tr.forward(
        params, SimpleNamespace(obs=obs, pos=pos, active=active), tr.initial_carry(active.shape), jnp.asarray(True)))


# ============================================================================ equivariance / padding
def test_permuting_the_agents_permutes_every_output():
    tr = trainer(6, group_size=3, max_groups=3)
    ts = step_inputs(jax.random.key(0), 6, 6)
    params = init_params(tr, 1, 2, ts)
    perm = np.array([3, 0, 5, 1, 4, 2])
    q, carry = forward(tr, params, ts)
    ts_p = SimpleNamespace(obs=ts.obs[perm], pos=ts.pos[perm], active=ts.active[perm])
    q_p, carry_p = forward(tr, params, ts_p)
    np.testing.assert_allclose(np.asarray(q_p), np.asarray(q)[perm], rtol=1e-5, atol=1e-6)
    # the same groups, with members renamed
    groups = {tuple(m[v]) for m, v in zip(np.asarray(carry["members"]), np.asarray(carry["valid"]), strict=True)}
    groups_p = {tuple(perm[m[v]]) for m, v in zip(np.asarray(carry_p["members"]), np.asarray(carry_p["valid"]),
                                                   strict=True)}
    assert groups == groups_p
    # the mixer is invariant
    mixer = StatelessMixer(8, 16)
    e = jax.random.normal(jax.random.key(3), (6, 16))
    qs = jax.random.normal(jax.random.key(4), (6,))
    mp = mixer.init(jax.random.key(5), qs, e, ts.active)
    np.testing.assert_allclose(mixer.apply(mp, qs[perm], e[perm], ts.active[perm]),
                               mixer.apply(mp, qs, e, ts.active), rtol=1e-5)


def test_padding_with_inactive_slots_changes_nothing():
    small, big = trainer(3, group_size=2, max_groups=2), trainer(7, group_size=2, max_groups=2)
    ts = step_inputs(jax.random.key(0), 3, 3)
    pad = lambda x: jnp.concatenate([x, jnp.zeros((4, *x.shape[1:]), x.dtype)])  # noqa: E731
    ts_big = SimpleNamespace(obs=pad(ts.obs), pos=pad(ts.pos), active=pad(ts.active))
    params = init_params(small, 1, 2, ts)
    q, carry = forward(small, params, ts)
    q_big, carry_big = forward(big, params, ts_big)  # the same parameters serve any n_max
    np.testing.assert_allclose(np.asarray(q_big)[:3], np.asarray(q), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(carry_big["members"], carry["members"])
    np.testing.assert_array_equal(carry_big["valid"], carry["valid"])
    e = jax.random.normal(jax.random.key(3), (3, 16))
    qs = jax.random.normal(jax.random.key(4), (3,))
    tot = small.mixer.apply(params["mixer"], qs, e, ts.active)
    np.testing.assert_allclose(big.mixer.apply(params["mixer"], pad(qs), pad(e), ts_big.active), tot, rtol=1e-5)

    # a model trained on 3 slots is evaluated on a world with 7 (its carry sized by the test world)
    ret = jax.jit(lambda p, k: small.greedy_returns(p, k, 4, big.base))(params, jax.random.key(6))
    np.testing.assert_allclose(ret, big.greedy_returns(params, jax.random.key(6), 4), rtol=1e-6)


# ============================================================================ groups and bridges
@pytest.mark.parametrize("n_live", [2, 5, 8])
def test_groups_have_the_configured_size_with_their_leader_first(n_live):
    n, k, g = 8, 4, 3
    key = jax.random.key(n_live)
    logits = jax.random.normal(key, (n,)) * 2
    ts = step_inputs(jax.random.fold_in(key, 1), n, n_live)
    members, valid = map(np.asarray, make_groups(logits, ts.pos, ts.active, k, g))
    p = np.asarray(jax.nn.sigmoid(logits))
    act = np.asarray(ts.active)
    lead = act & ((p > 0.5) | (np.arange(n) == np.argmax(np.where(act, p, -1))))
    n_groups = min(lead.sum(), g)
    assert valid[:, 0].sum() == n_groups >= 1
    leaders = members[valid[:, 0], 0]
    assert set(leaders) <= set(np.flatnonzero(lead))
    assert list(p[leaders]) == sorted(p[leaders], reverse=True)  # most likely first
    pos = np.asarray(ts.pos)
    for m, v in zip(members[:n_groups], valid[:n_groups], strict=True):
        assert v.sum() == min(k, n_live)  # the configured size (fewer only when fewer are alive)
        got = m[v]
        assert len(set(got)) == len(got) and act[got].all()
        d = np.linalg.norm(pos - pos[got[0]], axis=1)
        others = np.setdiff1d(np.flatnonzero(act), got)
        if len(others):  # the members are the leader's nearest
            assert d[got[1:]].max(initial=0) <= d[others].min()
    assert not valid[n_groups:].any()


def test_nearest_lists_self_first_then_by_distance():
    pos = jnp.array([[0.0, 0.0], [0.9, 0.0], [0.2, 0.0], [0.5, 0.0]])
    members, valid = nearest(pos, jnp.array([True, True, True, False]), 3)
    np.testing.assert_array_equal(members[0], [0, 2, 1])
    np.testing.assert_array_equal(members[1], [1, 2, 0])
    assert valid[:3].all() and not valid[3].any()


def test_a_bridge_is_updated_in_each_of_its_groups_in_turn():
    # a group "exchange" that adds 1 to every valid member's code: a bridge in two groups ends at 2
    def group(x, ok):
        return jnp.where(ok[..., None], x[..., 4:] + 1.0, 0.0)

    e = jnp.zeros((4, 4))
    members = jnp.array([[0, 1], [1, 2], [3, 3]])
    valid = jnp.array([[True, True], [True, True], [False, False]])
    codes = talk(group, 2, e, members, valid)
    np.testing.assert_array_equal(codes[:, 0], [1.0, 2.0, 1.0, 0.0])  # agent 1 is the bridge; 3 is in no group
    # order: group 1 gave the bridge code 1, group 2 took it as input and wrote 1 + 1


# ============================================================================ mixer and leader loss
def test_the_mixer_is_monotonic_in_every_agent_q_and_ignores_absent_agents():
    mixer = StatelessMixer(8, 16)
    active = jnp.array([True, True, True, False, True])
    e = jax.random.normal(jax.random.key(0), (64, 5, 12))
    qs = jax.random.normal(jax.random.key(1), (64, 5)) * 3
    params = mixer.init(jax.random.key(2), qs[0], e[0], active)
    grads = jax.vmap(jax.grad(lambda q, x: mixer.apply(params, q, x, active)))(qs, e)
    assert (grads[:, active] >= 0).all() and (grads[:, active] > 0).any()
    assert (grads[:, 3] == 0).all()


def test_leader_loss_matches_a_hand_computed_example():
    gain = jnp.array([1.0, 3.0, 2.0, 9.0])
    active = jnp.array([True, True, True, False])
    np.testing.assert_allclose(minmax(gain, active), [0.0, 1.0, 0.5, 0.0])
    logits = jnp.array([0.0, 2.0, -1.0, 5.0])
    # -y log s(l) - (1 - y) log(1 - s(l)): log 2, log(1 + e^-2), (log(1 + e) + log(1 + e^-1)) / 2
    want = (np.log(2) + np.log1p(np.exp(-2)) + 0.5 * (np.log1p(np.e) + np.log1p(np.exp(-1)))) / 3
    np.testing.assert_allclose(leader_loss(logits, gain, active), want, rtol=1e-6)
    np.testing.assert_allclose(minmax(jnp.full(4, 2.0), active), [0.5, 0.5, 0.5, 0.0])  # all equal: undecided


def hand_batch(tr, members, valid, active, next_active, seed=0):
    """A stored batch ``[B, T, ...]`` with the groups ``members``/``valid [G, k]`` at every step; ``active`` and
    ``next_active`` ``[B, T, n]``; random observations, actions and rewards."""
    (b, t, n), g = active.shape, members.shape[0]
    ks = jax.random.split(jax.random.key(seed), 5)
    obs, next_obs = (jax.random.uniform(k, (b, t, n, *tr.net.obs_shape)) * a[..., None]
                     for k, a in ((ks[0], active), (ks[1], next_active)))
    grid = lambda x: jnp.broadcast_to(x, (b, t, *x.shape))  # noqa: E731
    pos = jax.random.uniform(ks[4], (b, t, n, 2))
    trans = Transition(obs=obs, action=jax.random.randint(ks[2], (b, t, n), 0, tr.net.num_actions),
                       reward=jax.random.normal(ks[3], (b, t, n)) * active, active=active, next_obs=next_obs,
                       next_active=next_active, next_mask=jnp.ones((b, t, n, tr.net.num_actions), bool),
                       terminated=jnp.zeros((b, t), bool), first=jnp.zeros((b, t), bool).at[:, 0].set(True),
                       state=None, next_state=None,
                       extra={"members": grid(members), "valid": grid(valid) & jnp.take_along_axis(
                           active[..., None, :], grid(members).reshape(b, t, 1, -1), -1).reshape(b, t, g, -1),
                              "pos": pos, "next_pos": pos})
    return Sequence(trans=trans, h0=tr.initial_carry((b, n)))


@functools.cache
def online_and_target():
    """Parameters for any ``trainer(n)`` (none depends on the slot count or the group size), and other ones as the
    target network's."""
    tr, ts = trainer(4), step_inputs(jax.random.key(0), 4, 4)
    init = jax.jit(lambda ka, kb: tr.init_params(ka, kb, ts))  # one program for both
    return tuple(init(jax.random.key(a), jax.random.key(b)) for a, b in ((1, 2), (3, 4)))


def test_group_mixing_with_one_group_of_every_active_agent_is_global_mixing():
    kw = dict(group_size=4, max_groups=1, td_alone_coef=0.5, leader_coef=0.0)  # the leader loss is not mixed
    group, glob = trainer(4, **kw), trainer(4, mixing="global", **kw)
    assert group.config.mixing == "group"  # the default
    active = jnp.array([[True, True, True, False], [True, True, True, True]])[:, None].repeat(3, 1)
    next_active = active.at[1, 2, 0].set(False)  # a leaver: the group lives on without it
    batch = hand_batch(group, jnp.array([[2, 0, 3, 1]]), jnp.ones((1, 4), bool), active, next_active)
    m, v = with_singletons(batch.trans.extra["members"], batch.trans.extra["valid"], active)
    assert not v[..., 1:, :].any()  # every active agent is in the group: no singleton
    params, target = online_and_target()  # the same parameters serve both
    loss = lambda tr: tr.loss(params, target, batch, 0.9)[0]  # noqa: E731
    np.testing.assert_allclose(*jax.jit(lambda: (loss(group), loss(glob)))(), rtol=1e-5)  # one program


def test_group_mixing_by_hand_members_only_rewards_summed_invalid_groups_empty():
    tr = trainer(6, group_size=3, max_groups=3, leader_coef=0.0)
    members = jnp.array([[0, 1, 2], [2, 3, 0], [4, 5, 0]])  # 2 is a bridge; the third group is padding
    valid = jnp.array([[True, True, True], [True, True, False], [False, False, False]])
    active = jnp.broadcast_to(jnp.arange(6) < 5, (2, 3, 6))  # slot 5 is empty; 4 is active and in no group
    next_active = active.at[:, 2, 3].set(False).at[:, 2, 4].set(False)  # 3 and 4 leave at the last step
    batch = hand_batch(tr, members, valid, active, next_active)
    params, target = online_and_target()
    gamma = 0.5

    @jax.jit
    def loss_and_parts():  # the loss, and the local Qs and encodings it mixes
        t, ex = batch.trans, batch.trans.extra
        e, e_next = tr._encode_seq(params, batch)
        te_next = tr._encode_seq(target, batch)[1]
        nv = still_valid(ex["members"], ex["valid"], t.next_active)
        q_a = jnp.take_along_axis(tr._qs(params, e, ex["members"], ex["valid"])[0], t.action[..., None], -1)[..., 0]
        q_next = greedy_next(tr._qs(target, te_next, ex["members"], nv)[0],
                             tr._qs(params, e_next, ex["members"], nv)[0], t.next_mask)
        return tr.loss(params, target, batch, gamma)[0], e, te_next, q_a, q_next

    loss, e, te_next, q_a, q_next = loss_and_parts()
    # the same loss by hand: groups {0, 1, 2}, {2, 3} and {4} alone (the padding group counts nothing), each
    # mixed on its members only, with its members' rewards
    t = batch.trans
    err = []
    for m in ([0, 1, 2], [2, 3], [4]):
        q_g = tr.mixer.apply(params["mixer"], q_a[..., m], e[..., m, :], jnp.ones(len(m), bool))
        stay = t.next_active[..., m]
        nxt = tr.mixer.apply(target["mixer"], q_next[..., m], te_next[..., m, :], stay) * stay.any(-1)
        err.append(t.reward[..., m].sum(-1) + gamma * nxt - q_g)
    np.testing.assert_allclose(loss, jnp.mean(jnp.stack(err) ** 2), rtol=1e-5)
    assert float(jnp.abs(nxt[:, 2]).max()) == 0.0  # agent 4 alone left: worth 0 after its last step

    # a group's value moves with its valid members' Qs only
    m, v = with_singletons(members, valid, active[0, 0])  # [3 + 6, 3]: the groups, then one per slot
    qs = jax.random.normal(jax.random.key(7), (6,))
    mix = lambda q: np.asarray(tr._mix_groups(params, q, e[0, 0], m, v))  # noqa: E731
    base = mix(qs)
    for agent, moved in ((4, {3 + 4}), (3, {1}), (2, {0, 1}), (0, {0}), (5, set())):
        changed = set(np.flatnonzero(np.abs(mix(qs.at[agent].add(3.0)) - base) > 1e-6))
        assert changed == moved, (agent, changed)


def test_silenced_udan_has_the_same_parameters_and_every_code_0():
    tr = trainer(6, group_size=3, max_groups=3)
    mute = trainer(6, group_size=3, max_groups=3, communicate=False)
    ts = step_inputs(jax.random.key(0), 6, 5)
    params = init_params(tr, 1, 2, ts)
    assert jax.tree.structure(params) == jax.tree.structure(init_params(mute, 1, 2, ts))
    q_talk, carry = forward(tr, params, ts)
    q_mute, carry_mute = forward(mute, params, ts)
    _, e = tr._net(params, UDANNet.encode, tr.initial_carry((6,))["lstm"], tr._prep(ts.obs), jnp.asarray(True))
    np.testing.assert_allclose(q_mute, tr._net(params, UDANNet.q, e, jnp.zeros((6, SMALL["code"]))), rtol=1e-6)
    assert not np.allclose(q_talk, q_mute)  # the codes do change the Qs
    np.testing.assert_array_equal(carry["members"], carry_mute["members"])  # same groups, silent
    assert float(jnp.abs(mute.leader_gains(params, e, ts.pos, ts.active)).max()) == 0.0


def test_quiet_init_starts_with_a_silent_channel_that_learns():
    tr = trainer(6, group_size=3, max_groups=3, quiet_init=True)
    ts = step_inputs(jax.random.key(0), 6, 5)
    params = init_params(tr, 1, 2, ts)
    e = jax.random.normal(jax.random.key(3), (6, 16))
    code = jax.random.normal(jax.random.key(4), (6, SMALL["code"]))
    q = lambda p, c: tr._net(p, UDANNet.q, e, c)  # noqa: E731
    np.testing.assert_array_equal(q(params, code), q(params, jnp.zeros_like(code)))  # codes change nothing yet
    grad = jax.grad(lambda p: q(p, code).sum())(params)["agent"]["params"]["q1_code"]["kernel"]
    assert float(jnp.abs(grad).max()) > 0  # but the TD loss can give them weight


def test_without_talk_grad_the_codes_train_the_group_lstm_but_not_the_encoder():
    ts = step_inputs(jax.random.key(0), 6, 5)
    for talk_grad in (True, False):
        tr = trainer(6, group_size=3, max_groups=3, talk_grad=talk_grad)
        params = init_params(tr, 1, 2, ts)
        _, e = tr._net(params, UDANNet.encode, tr.initial_carry((6,))["lstm"], tr._prep(ts.obs), jnp.asarray(True))
        members, valid = tr.step_groups(params, e, ts, tr.initial_carry((6,)), jnp.asarray(True))[:2]

        def codes(p, tr=tr, members=members, valid=valid):
            _, e = tr._net(p, UDANNet.encode, tr.initial_carry((6,))["lstm"], tr._prep(ts.obs), jnp.asarray(True))
            return tr._talk(p, e, members, valid).sum()

        g = jax.jit(jax.grad(codes))(params)["agent"]["params"]
        size = lambda t: max(float(jnp.abs(x).max()) for x in jax.tree.leaves(t))  # noqa: E731
        assert size(g["group_talk"]) > 0
        assert (size(g["encoder"]) > 0) == talk_grad


@pytest.mark.parametrize("max_steps", [12, 9])
def test_shifted_targets_give_the_exact_loss_where_no_time_limit_cuts_a_sequence(max_steps):
    env = envs_jax.make("pursuit", map_size=16, max_steps=max_steps, n_wolves=(2, 4), n_sheep=(2, 4), n_max=4,
                        minimap=0)  # GCTDE-UDAN reads no global state
    exact, shifted = (make_train(UDANConfig(**{**SMALL, "rollout_len": 6, "buffer_size": 120, "group_size": 2,
                                               "max_groups": 2, "seq_targets": st}), env)
                      for st in ("exact", "shifted"))
    s = jax.jit(exact.init)(jax.random.key(0))  # one program each, not hundreds of single operations
    buffer = s.buffer
    rollout, add = jax.jit(exact._rollout), jax.jit(exact.buffer.add)
    for _ in range(4):  # 24 steps: episodes end at the last step of a sequence (12) or inside one (9)
        s, trans, _ = rollout(s)
        buffer = add(buffer, trans)
    batch = jax.jit(exact.buffer.sample)(buffer, jax.random.key(1)).experience
    loss = lambda tr: jax.jit(lambda b: tr.loss(s.params, s.target, b, 0.99)[0])(batch)  # noqa: E731  (one program)
    cut = 1.0 - shifted_ok(batch.trans.first, batch.trans.terminated)
    if max_steps % 6 == 0:
        assert float(cut.sum()) == 0
        np.testing.assert_allclose(loss(shifted), loss(exact), rtol=1e-5)
    else:  # the steps whose bootstrap is not stored get no loss; the others the exact one
        assert float(cut.sum()) > 0
        assert float(jnp.abs(loss(shifted) - loss(exact))) > 1e-6


def test_config_errors_name_the_field():
    for bad, field in ((dict(group_size=0), "group_size"), (dict(code=7), "code"), (dict(recurrent="gru"),
                       "recurrent"), (dict(leader_threshold=1.0), "leader_threshold"),
                       (dict(attn_radius=-1.0), "attn_radius"), (dict(leader_every=0), "leader_every"),
                       (dict(communicate="false"), "communicate"), (dict(quiet_init=1), "quiet_init"),
                       (dict(talk_grad=0), "talk_grad"), (dict(mixing="team"), "mixing")):
        with pytest.raises(ValueError, match=field):
            UDANConfig(**bad)
    with pytest.raises(ValueError, match="positions"):
        make_train(UDANConfig(**SMALL), envs_jax.make("matrix"))


# ============================================================================ learning
SIGNAL = dict(num_envs=32, rollout_len=1, total_steps=12_000, buffer_size=4_000, batch_size=64, learning_starts=512,
              eps_steps=6_000, target_update=20, lr=2e-3, gamma=0.0, torso="mlp", hidden=16)


def test_udan_learns_to_communicate_where_independent_dqn_cannot():
    env = envs_jax.make("signal")
    key, episodes = jax.random.key(3), 512
    starts, _ = jax.jit(jax.vmap(EpisodeStats(AutoReset(env)).reset))(jax.random.split(key, episodes))
    independent = float(jax.jit(jax.vmap(env.independent_return))(starts.inner).mean())  # ~0.68 for 2-4 agents
    got, state_udan = {}, None
    for cfg in (UDANConfig(**SIGNAL, code=8, max_groups=2), ValueConfig(algo="dqn", **SIGNAL)):
        tr = make_train(cfg, env)
        state, _ = jax.jit(jax.vmap(tr.train))(seed_keys(2))
        state_udan = state.params if cfg.algo == "udan" else state_udan
        got[cfg.algo] = np.asarray(jax.jit(jax.vmap(lambda p, t=tr: t.greedy_returns(p, key, episodes)))(
            state.params)).mean(1)
    assert (got["udan"] >= 0.97).all(), got  # every listener names the speaker's bit
    mute = make_train(UDANConfig(**SIGNAL, code=8, max_groups=2, communicate=False), env)  # same models, codes 0
    silent = np.asarray(jax.jit(jax.vmap(lambda p: mute.greedy_returns(p, key, episodes)))(state_udan)).mean(1)
    assert (silent <= independent + 0.05).all(), (silent, independent)  # what the listeners knew came by the codes
    # trained (the speaker names its bit) but capped at chance for the listeners
    assert (abs(got["dqn"] - independent) <= 0.05).all(), (got, independent)

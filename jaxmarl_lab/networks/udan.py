"""GCTDE-UDAN's modules: LSTM encoder, leader attention, group formation, bidirectional-LSTM
communication with bridge agents, local Q-network and a state-free monotonic mixer.

Shapes: ``n`` agent slots, ``H`` hidden size, ``C`` code size, ``G`` groups, ``k`` members
per group. Every function takes any leading batch dimensions ``[...]`` and masks inactive
slots, so a world padded with inactive slots gives the same numbers for its live agents.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxmarl_lab.networks.init import orthogonal
from jaxmarl_lab.networks.torsos import make_torso


def make_groups(logits, pos, active, group_size: int, max_groups: int, threshold: float = 0.5):
    """Leaders and their groups from leader logits ``[..., n]`` and positions ``[..., n, 2]``.

    A slot leads when it is active and its leader probability is above ``threshold``; the
    most likely active slot always leads, so there is at least one group. Up to
    ``max_groups`` leaders are kept, most likely first (the order in which groups talk). A
    leader's group is itself then its ``group_size - 1`` nearest active agents (Euclidean
    distance; ties by slot). Returns ``(members [..., G, k] int32, valid [..., G, k] bool)``:
    ``members[g, 0]`` is the leader and ``valid`` is False for padding (a group smaller
    than ``k`` when fewer agents are alive, or no ``g``-th leader).
    """
    n = logits.shape[-1]
    k = min(group_size, n)
    g_max = min(max_groups, n)
    score = jnp.where(active, logits, -jnp.inf)
    best = jnp.argmax(score, -1)
    lead = active & ((jax.nn.sigmoid(logits) > threshold) | (jnp.arange(n) == best[..., None]))
    order_key = jnp.where(lead, score, -jnp.inf)
    _, leaders = jax.lax.top_k(order_key, g_max)  # [..., G] most likely first
    is_leader = jnp.take_along_axis(lead, leaders, -1)
    members, valid = nearest(pos, active, k)  # [..., n, k] for every candidate leader
    members = jnp.take_along_axis(members, leaders[..., None], -2)
    valid = jnp.take_along_axis(valid, leaders[..., None], -2) & is_leader[..., None]
    return members, valid


def still_valid(members, valid, active):
    """``valid [..., G, k]`` less the members no longer ``active [..., n]`` (agents that left)."""
    flat = members.reshape(*members.shape[:-2], 1, -1)
    return valid & jnp.take_along_axis(active[..., None, :], flat, -1).reshape(valid.shape)


def with_singletons(members, valid, active):
    """The groups ``[..., G, k]`` then one group per slot, ``[..., G + n, k]``: slot ``i``'s holds ``i``
    alone and is valid where ``i`` is ``active [..., n]`` and in no valid group (the mixing groups of
    ``mixing="group"``, so that no agent is left without a TD signal)."""
    n, k = active.shape[-1], members.shape[-1]
    covered = ((members[..., None] == jnp.arange(n)) & valid[..., None]).any((-3, -2))  # [..., n]
    alone = active & ~covered
    solo = jnp.broadcast_to(jnp.arange(n, dtype=members.dtype)[:, None], (*active.shape, k))
    solo_valid = alone[..., None] & (jnp.arange(k) == 0)
    return jnp.concatenate([members, solo], -2), jnp.concatenate([valid, solo_valid], -2)


def gather_members(x, members):
    """Each group's members' values: ``x [..., n]`` to ``[..., G, k]``, ``x [..., n, D]`` to ``[..., G, k, D]``."""
    if x.ndim == members.ndim - 1:
        return jnp.take_along_axis(x[..., None, :], members, -1)
    return jnp.take_along_axis(x[..., None, :, :], members[..., None], -2)


def group_sum(x, members, valid):
    """The sum of ``x [..., n]`` over each group's valid members, ``[..., G]`` (0 for an empty group)."""
    return jnp.where(valid, gather_members(x, members), 0.0).sum(-1)


def mix_groups(mixer_fn, qs, e, members, valid):
    """Each group's mixed value ``[..., G]``: ``mixer_fn(q [..., G, k], e [..., G, k, H], valid [..., G, k])``
    on its members' ``qs [..., n]`` and encodings ``e [..., n, H]`` (one mixer of width ``k`` for all groups)."""
    return mixer_fn(gather_members(qs, members), gather_members(e, members), valid)


def nearest(pos, active, k: int):
    """Every slot's group if it led: itself then its ``k - 1`` nearest active agents, ``([..., n, k], [..., n, k])``."""
    n = pos.shape[-2]
    d = jnp.linalg.norm(pos[..., :, None, :] - pos[..., None, :, :], axis=-1)  # [..., n, n]
    eye = jnp.eye(n, dtype=bool)
    d = jnp.where(eye, -1.0, d)  # self first
    d = jnp.where(active[..., None, :], d, jnp.inf)
    d = d + jnp.arange(n) * 1e-6  # deterministic ties by slot
    neg, idx = jax.lax.top_k(-d, min(k, n))
    valid = jnp.isfinite(neg) & active[..., :, None]
    return idx.astype(jnp.int32), valid


class Encoder(nn.Module):
    """Torso then an LSTM cell, one step: ``(carry, obs, first) -> (carry, e [..., n, H])``.

    ``features`` (the torso) and ``step`` (the cell) are also methods of their own, so a
    sequence runs its torso over every step in one batched call and scans only the cell
    (the torso's gradient inside the scan was 10x the forward pass, measured).
    """

    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64

    def setup(self):
        self.features = make_torso(self.torso, self.hidden, self.obs_shape)
        self.cell = nn.OptimizedLSTMCell(self.hidden, recurrent_kernel_init=orthogonal())

    def step(self, carry, h, first):
        """The cell on torso features ``h``, the carry reset where ``first``."""
        carry = jax.tree.map(lambda c: jnp.where(first[..., None, None], 0.0, c), carry)
        return self.cell(carry, h)

    def __call__(self, carry, obs, first):
        return self.step(carry, self.features(obs), first)


class LeaderHead(nn.Module):
    """Scaled dot-product self-attention (Q = K = V = encodings) over the visible agents, then a
    dense layer: each slot's leader logit ``[..., n]``. ``visible [..., n, n]`` says who each
    slot attends to (itself always)."""

    @nn.compact
    def __call__(self, e, visible):
        n, h = e.shape[-2:]
        visible = visible | jnp.eye(n, dtype=bool)
        scores = jnp.einsum("...ih,...jh->...ij", e, e) / jnp.sqrt(h)
        att = jax.nn.softmax(jnp.where(visible, scores, -jnp.inf), -1)
        return nn.Dense(1)(jnp.einsum("...ij,...jh->...ih", att, e))[..., 0]


class GroupTalk(nn.Module):
    """A bidirectional LSTM over one group's members (leader first): ``(x [..., k, D], valid
    [..., k]) -> codes [..., k, C]``. Padding members are skipped (the carry passes them by)."""

    code: int = 32

    @nn.compact
    def __call__(self, x, valid):
        half = self.code // 2
        outs = []
        for reverse in (False, True):
            cell = nn.OptimizedLSTMCell(half, recurrent_kernel_init=orthogonal(),
                                        name="backward" if reverse else "forward")
            carry = cell.initialize_carry(jax.random.key(0), x[..., 0, :].shape)
            ys = []
            steps = range(x.shape[-2] - 1, -1, -1) if reverse else range(x.shape[-2])
            for t in steps:  # k is small (4 in pursuit): unrolled
                new, y = cell(carry, x[..., t, :])
                keep = valid[..., t, None]
                carry = jax.tree.map(lambda a, b, m=keep: jnp.where(m, a, b), new, carry)
                ys.append(jnp.where(keep, y, 0.0))
            outs.append(jnp.stack(ys[::-1] if reverse else ys, -2))
        return jnp.concatenate(outs, -1)


def talk(group_fn, code: int, e, members, valid):
    """The groups talk one after another (the order of ``members [..., G, k]``): codes ``[..., n, C]``.

    ``group_fn(x [..., k, D], valid [..., k]) -> [..., k, code]`` is one group's exchange. A
    member's input is its encoding and the code it holds so far, and its code becomes the
    group's output for it, so a bridge (a member of several groups) carries what it heard in
    one group into the next; non-members keep code 0. A ``lax.scan`` over the groups.
    """
    n = e.shape[-2]
    code0 = jnp.zeros((*e.shape[:-1], code), e.dtype)
    gather = lambda a, idx: jnp.take_along_axis(a, idx[..., None], -2)  # noqa: E731

    def one(codes, g):
        idx, ok = g
        out = group_fn(jnp.concatenate([gather(e, idx), gather(codes, idx)], -1), ok)
        hit = jax.nn.one_hot(idx, n, dtype=e.dtype) * ok[..., None]  # [..., k, n]; padding writes nothing
        written = jnp.einsum("...kn,...kc->...nc", hit, out)
        return jnp.where(hit.sum(-2)[..., None] > 0, written, codes), None

    groups = (jnp.moveaxis(members, -2, 0), jnp.moveaxis(valid, -2, 0))
    return jax.lax.scan(one, code0, groups)[0]


def talk_alone(group_fn, code: int, e, members, valid):
    """Every group on its own (no bridges, codes start at 0): ``[..., G, k, C]``, for the leader targets."""
    x = jnp.take_along_axis(e[..., None, :, :], members[..., None], -2)  # [..., G, k, H]
    return group_fn(jnp.concatenate([x, jnp.zeros((*x.shape[:-1], code), x.dtype)], -1), valid)


class UDANNet(nn.Module):
    """The agent side of GCTDE-UDAN. Methods (``apply(..., method=...)``):

    * ``encode(carry, obs, first) -> (carry, e)``; ``leader(e, visible) -> logits``;
    * ``group(x, valid) -> codes``: one group's bidirectional LSTM (:class:`GroupTalk`),
      used by :func:`talk` and :func:`talk_alone`;
    * ``q(e, code) -> [..., n, A]``: the local Q-network on (encoding, code); code 0 is
      "without communication". With ``quiet_init`` the code enters its first layer through a
      kernel of its own that starts at zero, so an untrained channel changes no Q-value and the
      codes gain weight only as the TD loss finds them useful.
    ``__call__`` runs all of them once (for ``init``).
    """

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    code: int = 32
    group_size: int = 4
    max_groups: int = 20
    quiet_init: bool = False

    def setup(self):
        self.encoder = Encoder(self.obs_shape, self.torso, self.hidden)
        self.leader_head = LeaderHead()
        self.group_talk = GroupTalk(self.code)
        self.q1 = nn.Dense(self.hidden)
        if self.quiet_init:
            self.q1_code = nn.Dense(self.hidden, use_bias=False, kernel_init=nn.initializers.zeros)
        self.q2 = nn.Dense(self.num_actions)

    def initial_carry(self, lead: tuple[int, ...]):
        z = jnp.zeros((*lead, self.hidden), jnp.float32)
        return z, z

    def encode(self, carry, obs, first):
        return self.encoder(carry, obs, first)

    def features(self, obs):
        return self.encoder.features(obs)

    def encode_step(self, carry, h, first):
        return self.encoder.step(carry, h, first)

    def leader(self, e, visible):
        return self.leader_head(e, visible)

    def group(self, x, valid):
        return self.group_talk(x, valid)

    def q(self, e, code):
        h = self.q1(e) + self.q1_code(code) if self.quiet_init else self.q1(jnp.concatenate([e, code], -1))
        return self.q2(nn.relu(h))

    def __call__(self, carry, obs, first, pos, active):
        carry, e = self.encode(carry, obs, first)
        logits = self.leader(e, active[..., None, :] & active[..., :, None])
        members, valid = make_groups(logits, pos, active, self.group_size, self.max_groups)
        talk_alone(self.group, self.code, e, members, valid)  # (talk's lax.scan cannot create parameters)
        return carry, self.q(e, jnp.zeros((*e.shape[:-1], self.code), e.dtype))


class StatelessMixer(nn.Module):
    """QMIX-style monotonic mixer with no global state, whose size does not depend on the agent count.

    Each agent's first-layer weights come from a hypernetwork of its own encoding,
    ``|W1_i| = |f(e_i)| [E]``; biases and the second layer come from the masked mean of
    the encodings. ``Q_tot = |w2| . elu(sum_i active_i q_i |W1_i| + b1) + V``: monotonic in
    every ``q_i``; absent agents contribute nothing. The agent axis is any set of slots: all agents
    (one ``Q_tot``) or, through :func:`mix_groups`, each group's ``k`` members (one value per group).
    """

    embed: int = 32
    hyper_embed: int = 64

    @nn.compact
    def __call__(self, qs, e, active):
        w = active.astype(qs.dtype)
        w1 = jnp.abs(nn.Dense(self.embed)(nn.relu(nn.Dense(self.hyper_embed)(e))))  # [..., n, E]
        mean = (e * w[..., None]).sum(-2) / jnp.maximum(w.sum(-1, keepdims=True), 1.0)
        b1 = nn.Dense(self.embed)(mean)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", qs * w, w1) + b1)
        w2 = jnp.abs(nn.Dense(self.embed)(nn.relu(nn.Dense(self.hyper_embed)(mean))))
        v = nn.Dense(1)(nn.relu(nn.Dense(self.embed)(mean)))[..., 0]
        return (hidden * w2).sum(-1) + v

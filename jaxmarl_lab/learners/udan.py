"""GCTDE-UDAN (Group Centralised Training, Decentralised Execution for an Unfixed, Dynamic
Agent Number), on the value-based core.

Per step and agent slot (modules in :mod:`jaxmarl_lab.networks.udan`):

1. an LSTM encoder turns the observation into an encoding ``e_i`` (reset at episode starts);
2. scaled dot-product self-attention over the agents in view (``Q = K = V = e``, masked for
   inactive agents and agents farther than ``attn_radius`` world units, e.g. grid cells), a dense
   layer and a sigmoid give
   each agent's probability of leading a group (paper eq. 1, 5);
3. every ``group_interval`` steps (T, and at episode starts) groups are rebuilt: each agent
   with probability above ``leader_threshold`` leads, and the most likely agent always leads,
   so there is at least one group; up to ``max_groups`` leaders, most likely first, each form a
   group with their ``group_size - 1`` nearest active agents (``TimeStep.pos``). Between
   rebuilds groups keep their members, less those who left;
4. the groups talk in turn through a bidirectional LSTM over their members (leader first,
   then by distance); a member's input is its encoding and the code it holds so far, and its
   code becomes the group's output for it, so an agent picked by several leaders (a bridge) is
   updated in each of its groups in turn and carries what it heard into the next (eqs. 2-3);
5. the local Q-network takes (encoding, code); code 0 means "without communication";
6. a QMIX-style monotonic mixer with no global state combines the local Qs
   (:class:`~jaxmarl_lab.networks.udan.StatelessMixer`), per group (``mixing="group"``, the
   default) or over all agents (``mixing="global"``); see below.

Training (one gradient step = one sampled batch of stored sequences, R2D2-style: each env's
rollout with the LSTM state it started from, and the groups it acted in; the paper's buffer
holds ``(O_t, A_t, R_t, O_t+1, C_t)``):

* TD loss of the mixed value with communication (double Q, target network). ``td_alone_coef``
  (default 0) adds the same TD loss with every code 0, training what an agent is worth alone
  for the leader targets; the paper has no such term (the README's Table II section shows what
  it does to pursuit);
* ``mixing`` (paper ambiguities A8, A9: eqs. 19-21 as printed have one global ``Q_tot``, while the
  method's name, "Group Centralized Training within the group", and "[fit] the Q value of each
  group" say a value per group). ``"global"``: one ``Q_tot`` of every active agent, the team's
  summed reward, one TD error per step (A8(a)). ``"group"`` (A8(b)), our reading where the paper
  says nothing:

  - the groups are those the agents acted in at ``t`` (the stored ``members``/``valid``, the
    paper's ``C_t``); the bootstrap at ``t + 1`` uses the same groups less the members that left
    (A9: only ``C_t`` is stored), and a group none of whose members remains is worth 0 there;
  - every active agent in no group forms a group of its own (it is mixed alone, with its own
    reward), so no agent is left without a TD signal (the paper does not say; its code stays 0);
  - ``Q_g`` = the same ``StatelessMixer`` (one parameter set for every group, so the parameters
    are those of ``"global"``) on the group's valid members' Qs and encodings, a mixer of width
    ``k`` = ``group_size``: the fixed width the paper argues for; the target likewise with the
    target network's next Qs;
  - each group's reward is the sum of its valid members' rewards: the team's reward restricted
    to the group. The paper's buffer holds only the global ``R_t`` (A9), but every world here
    reports a reward per agent slot (``"global"``'s team reward is their sum), and with ``R_t``
    each group would have to predict the whole team's return from its own members' Qs, the other
    groups' rewards being noise to it. A bridge's reward counts in each of its groups;
  - the loss is the mean squared TD error over the valid (group, step) pairs: a group with no
    valid member, and a step that gets no loss, counts nothing. With one group holding every
    active agent it is the ``"global"`` loss (but for a step after which every agent has left
    and the episode goes on: ``"global"`` bootstraps from the mixer of no agent, not 0).

  ``td_alone_coef`` and the leader loss are the same with either;
* ``seq_targets="shifted"`` (as in the value core) takes each step's next encoding from the next
  stored step (one torso and cell pass per stored step instead of two, for the online and the
  target network) and drops the steps of a time-limit end before a sequence's last step. Where
  episodes end only at sequence ends (pursuit: 300-step episodes, 30-step rollouts) it is the
  exact loss;
* the leader classifier by binary cross-entropy (eq. 9) against the min-max normalised gain
  of communicating (eqs. 4, 7): for every active agent ``i``, the group it would lead talks
  on its own, and the gain is the mean over the group's members of
  ``max_a Q(o_j, c_j) - max_a Q(o_j, 0)``; gains are min-max normalised over the active agents
  of each step (0.5 for all when they are equal). The classifier gets no gradient into the
  encoder (it is a separate net trained by its own loss, as in the paper); ``leader_coef``
  weighs it. It is trained on every ``leader_every``-th stored step (default T: leaders only
  matter where groups are rebuilt, and the gain of every would-be leader costs ~20 group
  exchanges per step against 5 for acting).

Choices where the paper is silent (configurable): ``group_size`` 4 (the paper's pursuit
value), T = ``group_interval`` 10 steps, ``max_groups`` 5, the gain averaged over a group's
members, and leaders chosen deterministically (threshold) - exploration comes from the
epsilon-greedy actions. ``communicate=False`` silences every code (all 0) with the same
parameters: trained so, it is the ablation without communication; a model trained with
communication and evaluated so measures what its codes are worth. The agent count is
whatever the world draws per episode; every shape depends only on ``n_max``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax

from envs_jax.core import Env
from jaxmarl_lab.learners.losses import greedy_next, taken, td_loss
from jaxmarl_lab.learners.protocol import LearnerInfo
from jaxmarl_lab.learners.value import ValueConfig, ValueTrainer, epsilon_greedy, shifted_ok
from jaxmarl_lab.networks.udan import (
    StatelessMixer,
    UDANNet,
    group_sum,
    make_groups,
    mix_groups,
    nearest,
    still_valid,
    talk,
    talk_alone,
    with_singletons,
)


@dataclass(frozen=True)
class UDANConfig(ValueConfig):
    """GCTDE-UDAN hyperparameters: the value-based ones plus groups and communication."""

    algo: str = "udan"
    recurrent: str = "lstm"
    code: int = 32  # communication code size (even: half per LSTM direction)
    group_size: int = 4  # members per group, the leader included
    group_interval: int = 10  # T: steps between group rebuilds
    max_groups: int = 5  # leaders kept per step
    leader_threshold: float = 0.5
    attn_radius: float | None = None  # attention over agents within this distance in world units (cells); None: all
    leader_coef: float = 1.0
    td_alone_coef: float = 0.0
    leader_every: int | None = None  # leader loss on every k-th stored step of a sequence; None: group_interval
    quiet_init: bool = False  # the code's kernel in the Q-network's first layer starts at 0 (silent channel)
    communicate: bool = True  # False: every code is 0 (the ablation "without communication"; same parameters)
    talk_grad: bool = True  # False: the codes' gradient trains the group LSTM only, not the encoder (talks on sg(e))
    mixing: str = "group"  # group: a mixed value and TD error per group (A8(b)) | global: one Q_tot of all agents
    algos: ClassVar[tuple[str, ...]] = ("udan",)
    # what runs saved before an option existed did (the experiment store's ``with_new_defaults``)
    before_added: ClassVar[dict[str, Any]] = {"mixing": "global"}

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.recurrent != "lstm":
            raise ValueError(f"udan's encoder is an LSTM: recurrent must be 'lstm', got {self.recurrent!r}")
        for f in ("code", "group_size", "group_interval", "max_groups") + (() if self.leader_every is None
                                                                          else ("leader_every",)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        if self.code % 2:
            raise ValueError(f"code must be even (half per LSTM direction), got {self.code}")
        if not 0 < self.leader_threshold < 1:
            raise ValueError(f"leader_threshold must be in (0, 1), got {self.leader_threshold}")
        if self.attn_radius is not None and not self.attn_radius > 0:
            raise ValueError(f"attn_radius must be > 0 or None, got {self.attn_radius}")
        for f in ("communicate", "quiet_init", "talk_grad"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{f} must be True or False, got {getattr(self, f)!r}")
        if self.mixing not in ("group", "global"):
            raise ValueError(f"mixing must be 'group' or 'global', got {self.mixing!r}")
        for f in ("leader_coef", "td_alone_coef"):
            if getattr(self, f) < 0:
                raise ValueError(f"{f} must be >= 0, got {getattr(self, f)}")


class UDANTrainer(ValueTrainer):
    """GCTDE-UDAN bound to one world; see the module docstring. Same protocol as every trainer."""

    @property
    def info(self) -> LearnerInfo:
        """Recurrent, no parameter tied to ``n_max`` (no agent ids, a state-free mixer), no global state."""
        return LearnerInfo(recurrent=True, slot_dependent=False, uses_state=False,
                           action_specs=frozenset({"discrete"}))

    def __init__(self, config: UDANConfig, env: Env):
        super().__init__(config, env)
        probe = jax.eval_shape(env.reset, jax.random.key(0))[1]
        if probe.pos is None:
            raise ValueError(f"udan groups agents by distance: {env!r} reports no positions (TimeStep.pos)")
        cfg = config
        extent = env.pos_extent or 1.0  # world units per unit of TimeStep.pos
        self.attn_radius = None if cfg.attn_radius is None else cfg.attn_radius / extent  # in pos units
        self.k = min(cfg.group_size, self.n)
        self.g = min(cfg.max_groups, self.n)
        self.net = UDANNet(env.num_actions, tuple(env.obs_shape), cfg.torso, cfg.hidden, cfg.code, self.k, self.g,
                           cfg.quiet_init)
        self.mixer = StatelessMixer(cfg.mixer_embed, cfg.hyper_embed)

    # ----- carry: LSTM state, the current groups and their age ---------------------
    def initial_carry(self, lead: tuple[int, ...]) -> dict:
        """The agents' carry for ``lead = (*batch, n)`` slots."""
        batch = lead[:-1]
        return {"lstm": self.net.initial_carry(lead), "members": jnp.zeros((*batch, self.g, self.k), jnp.int32),
                "valid": jnp.zeros((*batch, self.g, self.k), bool), "age": jnp.zeros(batch, jnp.int32)}

    def init_params(self, k_net, k_mix, ts) -> dict:
        obs = self._prep(ts.obs)
        agent = self.net.init(k_net, self.net.initial_carry((self.n,)), obs, jnp.asarray(True), ts.pos, ts.active)
        e = jnp.zeros((self.n, self.config.hidden))
        return {"agent": agent, "mixer": self.mixer.init(k_mix, jnp.zeros((self.n,)), e, ts.active)}

    def _net(self, params, method, *args):
        return self.net.apply(params["agent"], *args, method=method)

    def _talk(self, params, e, members, valid, alone: bool = False):
        """Codes of the groups talking in turn ``[..., n, C]`` (or each alone, ``[..., G, k, C]``)."""
        if not self.config.communicate:
            return jnp.zeros((*(members.shape if alone else e.shape[:-1]), self.config.code), e.dtype)
        group = lambda x, ok: self._net(params, UDANNet.group, x, ok)  # noqa: E731
        if not self.config.talk_grad:
            e = jax.lax.stop_gradient(e)
        return (talk_alone if alone else talk)(group, self.config.code, e, members, valid)

    def visible(self, pos, active):
        """Who each slot attends to ``[..., n, n]``: active agents within ``attn_radius``."""
        vis = active[..., None, :] & active[..., :, None]
        if self.attn_radius is not None:
            d = jnp.linalg.norm(pos[..., :, None, :] - pos[..., None, :, :], axis=-1)
            vis = vis & (d <= self.attn_radius)
        return vis

    def step_groups(self, params, e, ts, carry, first):
        """The groups to act in: rebuilt at episode starts and every T steps, else kept (minus leavers)."""
        logits = self._net(params, UDANNet.leader, e, self.visible(ts.pos, ts.active))
        members, valid = make_groups(logits, ts.pos, ts.active, self.k, self.g, self.config.leader_threshold)
        rebuild = first | (carry["age"] >= self.config.group_interval)
        keep_valid = still_valid(carry["members"], carry["valid"], ts.active)
        members = jnp.where(rebuild[..., None, None], members, carry["members"])
        valid = jnp.where(rebuild[..., None, None], valid, keep_valid)
        age = jnp.where(rebuild, 1, carry["age"] + 1)
        return members, valid, age

    # ----- acting ---------------------------------------------------------------------
    def forward(self, params, ts, hidden, first):
        """One step of the agents: Q-values with communication ``[..., n, A]`` and the new carry
        (``ts`` needs ``obs``, ``pos`` and ``active``)."""
        lstm, e = self._net(params, UDANNet.encode, hidden["lstm"], self._prep(ts.obs), first)
        members, valid, age = self.step_groups(params, e, ts, hidden, first)
        q = self._net(params, UDANNet.q, e, self._talk(params, e, members, valid))
        return q, {"lstm": lstm, "members": members, "valid": valid, "age": age}

    def explore(self, params, ts, key: jax.Array, eps, carry: Any = None, first: jax.Array | None = None
                ) -> tuple[jax.Array, dict]:
        """Epsilon-greedy legal actions ``[E, n]`` with communication, and the new carry."""
        if carry is None:
            carry = self.initial_carry(ts.active.shape)
        if first is None:
            first = jnp.ones(ts.active.shape[:-1], bool)
        q, carry = self.forward(params, ts, carry, first)
        return epsilon_greedy(key, q, ts.action_mask, eps), carry

    def _extra(self, ts, nxt, hidden):
        return {"members": hidden["members"], "valid": hidden["valid"], "pos": ts.pos,
                "next_pos": nxt.info["final"].pos}

    # ----- learning -------------------------------------------------------------------
    def _encode_seq(self, params, seq):
        """Encodings of every step and of every step's own next observation, ``[B, T, n, H]`` twice
        (``seq_targets="shifted"``: of the next stored step, and the last step's own next observation).

        Only the LSTM cell is scanned over time: the torso runs once over all observations and
        the next observations' cell step once over the stored carries (gradient 1.5x faster, measured)."""
        tr = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), seq.trans)  # time-major
        shifted = self.config.seq_targets == "shifted"
        nxt = tr.next_obs[-1:] if shifted else tr.next_obs
        h, h_next = (self._net(params, UDANNet.features, self._prep(o)) for o in (tr.obs, nxt))

        def f(carry, x):
            carry, e = self._net(params, UDANNet.encode_step, carry, *x)
            return carry, (carry, e)

        _, (carries, e) = jax.lax.scan(f, seq.h0["lstm"], (h, tr.first))
        if shifted:
            last = jax.tree.map(lambda c: c[-1:], carries)
            e_next = jnp.concatenate([e[1:], self._net(params, UDANNet.encode_step, last, h_next,
                                                       jnp.zeros_like(tr.first[-1:]))[1]], 0)
        else:
            _, e_next = self._net(params, UDANNet.encode_step, carries, h_next, jnp.zeros_like(tr.first))  # batched
        return jnp.swapaxes(e, 0, 1), jnp.swapaxes(e_next, 0, 1)

    def _qs(self, params, e, members, valid):
        """Local Qs with and without communication, ``[..., n, A]`` twice."""
        code = self._talk(params, e, members, valid)
        return self._net(params, UDANNet.q, e, code), self._net(params, UDANNet.q, e, jnp.zeros_like(code))

    def _mix_groups(self, params, qs, e, members, valid):
        """The mixer of ``params`` on each group's members: ``[..., G]`` from ``qs [..., n]`` and ``e [..., n, H]``."""
        return mix_groups(lambda q, x, ok: self.mixer.apply(params["mixer"], q, x, ok), qs, e, members, valid)

    def leader_gains(self, params, e, pos, active):
        """Gain of communicating in the group each agent would lead (eq. 7), ``[..., n]``, no gradient."""
        members, valid = nearest(pos, active, self.k)  # [..., n, k]
        gather = lambda a: jnp.take_along_axis(a[..., None, :, :], members[..., None], -2)  # noqa: E731
        code = self._talk(params, e, members, valid, alone=True)  # [..., n, k, C]
        with_c = self._net(params, UDANNet.q, gather(e), code).max(-1)
        alone = self._net(params, UDANNet.q, e, jnp.zeros((*e.shape[:-1], self.config.code))).max(-1, keepdims=True)
        w = valid.astype(jnp.float32)
        gain = ((with_c - gather(alone)[..., 0]) * w).sum(-1) / jnp.maximum(w.sum(-1), 1.0)
        return jax.lax.stop_gradient(gain)

    def loss(self, params, target, batch, gamma):
        """TD losses (with and without communication; of each group's or of the global mixed value, by ``mixing``)
        plus the leader loss, on ``Sequence``s ``[B, T, ...]``."""
        cfg = self.config
        tr, ex = batch.trans, batch.trans.extra
        e, e_next = self._encode_seq(params, batch)
        te_next = self._encode_seq(target, batch)[1]
        act = tr.active.astype(jnp.float32)
        nxt_act = tr.next_active.astype(jnp.float32)
        next_valid = still_valid(ex["members"], ex["valid"], tr.next_active)
        q_c, q_s = self._qs(params, e, ex["members"], ex["valid"])
        on_c, on_s = self._qs(params, e_next, ex["members"], next_valid)
        tg_c, tg_s = self._qs(target, te_next, ex["members"], next_valid)
        cont = gamma * (1.0 - tr.terminated.astype(jnp.float32))
        valid = act.max(-1)
        if cfg.seq_targets == "shifted":
            valid = valid * shifted_ok(tr.first, tr.terminated)
        if cfg.mixing == "global":
            reward = (tr.reward * act).sum(-1)
        else:  # the groups acted in, each ungrouped agent alone; the same groups less the leavers at t + 1
            mix_m, mix_v = with_singletons(ex["members"], ex["valid"], tr.active)
            mix_next = still_valid(mix_m, mix_v, tr.next_active)
            reward = group_sum(tr.reward, mix_m, mix_v)  # [B, T, G + n]
            weight = valid[..., None] * mix_v.any(-1)
            alive = mix_next.any(-1)  # a group none of whose members remains is worth 0 after t

        def td(q, online_next, target_next):
            q_a = taken(q, tr.action)
            q_next = greedy_next(target_next, online_next if cfg.double_q else None, tr.next_mask)
            if cfg.mixing == "global":
                q_tot = self.mixer.apply(params["mixer"], q_a, e, act)
                nxt = self.mixer.apply(target["mixer"], q_next, te_next, nxt_act)
                return td_loss(jax.lax.stop_gradient(reward + cont * nxt), q_tot, valid), q_a
            q_g = self._mix_groups(params, q_a, e, mix_m, mix_v)
            nxt = jnp.where(alive, self._mix_groups(target, q_next, te_next, mix_m, mix_next), 0.0)
            return td_loss(jax.lax.stop_gradient(reward + cont[..., None] * nxt), q_g, weight), q_a

        total, q_a = td(q_c, on_c, tg_c)
        if cfg.td_alone_coef:  # a zero weight skips the term's work (known when tracing)
            total = total + cfg.td_alone_coef * td(q_s, on_s, tg_s)[0]
        if cfg.leader_coef:  # on every k-th step: leaders only act at group rebuilds (every T steps)
            every = cfg.group_interval if cfg.leader_every is None else cfg.leader_every
            e_sg, pos, active = (x[:, ::every] for x in (jax.lax.stop_gradient(e), ex["pos"], tr.active))
            logits = self._net(params, UDANNet.leader, e_sg, self.visible(pos, active))
            bce = leader_loss(logits, self.leader_gains(params, e_sg, pos, active), active)
            total = total + cfg.leader_coef * bce
        return total, q_a


def minmax(gain: jax.Array, active: jax.Array) -> jax.Array:
    """Gains min-max normalised to ``[0, 1]`` over the active slots of each step (0.5 when all equal, 0 if inactive)."""
    lo = jnp.where(active, gain, jnp.inf).min(-1, keepdims=True)
    hi = jnp.where(active, gain, -jnp.inf).max(-1, keepdims=True)
    span = hi - lo
    y = jnp.where(span > 1e-8, (gain - lo) / jnp.where(span > 1e-8, span, 1.0), 0.5)
    return jnp.where(active, y, 0.0)


def leader_loss(logits: jax.Array, gain: jax.Array, active: jax.Array) -> jax.Array:
    """Binary cross-entropy of the leader probabilities against the normalised gains (eq. 9), mean over active."""
    w = active.astype(jnp.float32)
    bce = optax.sigmoid_binary_cross_entropy(logits, minmax(gain, active))
    return (bce * w).sum() / jnp.maximum(w.sum(), 1.0)


def make_train(config: UDANConfig, env: Env) -> UDANTrainer:
    """The GCTDE-UDAN learner on ``env``."""
    return UDANTrainer(config, env)

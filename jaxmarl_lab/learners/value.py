"""The value-based family on one core: independent DQN / Double DQN, VDN, QMIX and the
takeout paper's centralised manager DQN.

``make_train(config, env)`` returns a :class:`ValueTrainer`, a learner of the protocol
(:class:`~jaxmarl_lab.learners.protocol.Trainer`): pure ``init(key)`` and
``update(state)``; ``trainer.train(key)`` is the whole run as one ``lax.scan``, so
``jax.jit(jax.vmap(trainer.train))(keys)`` trains many seeds in one call, and the host
loop (:mod:`jaxmarl_lab.runner`) runs the same ``update`` in jitted chunks.

One update = a rollout of ``rollout_len`` steps in ``num_envs`` parallel envs with
epsilon-greedy acting (:meth:`ValueTrainer.explore` with the scheduled epsilon; the protocol's
``act`` is the greedy policy, or epsilon ``eps_end``), the transitions added to a flashbax item buffer (observations
kept in the world's dtype, ``uint8`` for grids), then ``grad_steps`` gradient steps on
sampled batches and a target update (hard every ``target_update`` updates when it is
> 1, soft with ``tau = target_update`` when <= 1).

Losses (all masked by ``active``: a slot that did not act contributes nothing, a slot
that left the episode is not bootstrapped):

* ``dqn``: per-agent TD error ``r_i + g (1 - term) Q'_i(o'_i, a*) - Q_i(o_i, a_i)``;
  ``a*`` from the online network (double Q) or the target network; with ``team_reward``
  every agent's ``r_i`` is the team's ``sum_j r_j`` (the GCTDE-UDAN paper's protocol);
* ``vdn``: ``Q_tot = sum_i Q_i`` against ``sum_i r_i + g (1 - term) sum_i Q'_i``;
* ``qmix``: ``Q_tot = mixer(Q, s)`` (pymarl's monotonic mixer); ``s`` is the world's
  global state, or the masked mean of the agents' observations when it has none;
* ``manager``: one network sees every agent's view (``ManagerQ``) and its target is
  the sum of the agents' Qs (takeout paper, eqs. 11-12).

Recurrent agents (``recurrent="gru"`` or ``"lstm"``): the buffer stores each env's
rollout of ``rollout_len`` steps as one sequence with the hidden state the agents had
at its start (R2D2's stored state); the loss unrolls the online and target networks
over the sequence from that state, resetting at episode starts, and bootstraps each
step from the cell applied to its own next observation (the true last observation of
an episode, not the next episode's first). ``seq_targets="shifted"`` bootstraps from the
next stored step instead (R2D2 / JaxMARL: one cell step per stored step, not two; the
same loss where sequences hold no time-limit end before their last step).

Optimisers: ``adam``, ``rmsprop`` or ``radam``, gradients clipped by global norm;
``anneal_lr`` decays the learning rate linearly to 0 over the run's updates.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import flashbax as fbx
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_jax.core import Discrete, Env
from jaxmarl_lab.learners.common import LoopState, TrainerBase, clipped_optimizer, global_state, set_hyperparam
from jaxmarl_lab.learners.losses import greedy_next, taken, td_loss
from jaxmarl_lab.learners.onpolicy import masked_mean
from jaxmarl_lab.learners.protocol import LearnerInfo
from jaxmarl_lab.networks import AgentQ, ManagerQ, PerAgentQ, QMixer, RecurrentQ, vdn_mix
from jaxmarl_lab.networks.agents import ID_AT, INITS
from jaxmarl_lab.networks.torsos import torso_kind

ALGOS = ("dqn", "vdn", "qmix", "manager")


@dataclass(frozen=True)
class ValueConfig:
    """Hyperparameters of the value-based learners (pymarl-like defaults)."""

    algo: str = "qmix"
    num_envs: int = 8
    rollout_len: int = 8
    total_steps: int = 100_000  # env-steps summed over the parallel envs
    buffer_size: int = 20_000  # transitions
    batch_size: int = 32
    grad_steps: int = 1  # gradient steps per update
    learning_starts: int = 1_000  # env-steps before learning
    gamma: float = 0.99
    lr: float = 5e-4
    optimizer: str = "adam"  # adam | rmsprop | radam
    anneal_lr: bool = False  # decay the learning rate linearly to 0 over the run's updates
    max_grad_norm: float = 10.0
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_steps: int = 50_000  # env-steps to go from eps_start to eps_end
    eps_schedule: str = "linear"  # linear | exponential
    target_update: float = 200  # > 1: hard copy every N updates; <= 1: soft update with this tau
    double_q: bool = True
    share_params: bool = True  # dqn only: False gives every slot its own network
    team_reward: bool = False  # dqn only: every agent learns from the team's summed reward (VDN/QMIX always do)
    agent_id: bool = True
    torso: str = "auto"  # mlp | cnn | auto
    hidden: int = 64
    mixer_embed: int = 32
    hyper_embed: int = 64
    mixer_init_scale: float | None = None  # qmix: orthogonal init of this scale for the mixer's kernels; None: flax's
    mlp_layers: int = 2  # dense layers of the MLP torso
    agent_init: str = "lecun"  # shared agents' torso and Q-head kernels: lecun (flax's lecun_normal) | orthogonal
    agent_id_at: str = "features"  # shared agents' one-hot id joins: features (the torso's output) | obs (MLP torso)
    recurrent: str = "none"  # none | gru | lstm
    # recurrent: what each stored step bootstraps from. "exact": the agents' cell applied to the step's own next
    # observation (also at episode ends inside a sequence); "shifted": the next stored step of the sequence
    # (R2D2 / JaxMARL; one cell application per step instead of two), the last step its own next observation, and
    # a step whose episode was truncated before the sequence's last step gets no loss. Both give the same loss
    # where stored sequences never hold a truncated episode end before their last step.
    seq_targets: str = "exact"
    algos: ClassVar[tuple[str, ...]] = ALGOS  # the algo names this config accepts

    def __post_init__(self) -> None:
        if self.algo not in self.algos:
            raise ValueError(f"algo must be one of {self.algos}, got {self.algo!r}")
        for f in ("num_envs", "rollout_len", "total_steps", "buffer_size", "batch_size", "grad_steps", "hidden",
                  "eps_steps", "mlp_layers"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.optimizer not in ("adam", "rmsprop", "radam"):
            raise ValueError(f"optimizer must be 'adam', 'rmsprop' or 'radam', got {self.optimizer!r}")
        if not isinstance(self.anneal_lr, bool):
            raise ValueError(f"anneal_lr must be True or False, got {self.anneal_lr!r}")
        if self.mixer_init_scale is not None and not (isinstance(self.mixer_init_scale, int | float)
                                                      and self.mixer_init_scale > 0):
            raise ValueError(f"mixer_init_scale must be None or > 0, got {self.mixer_init_scale!r}")
        if self.eps_schedule not in ("linear", "exponential"):
            raise ValueError(f"eps_schedule must be 'linear' or 'exponential', got {self.eps_schedule!r}")
        if not (0 <= self.eps_end <= self.eps_start <= 1):
            raise ValueError(f"need 0 <= eps_end <= eps_start <= 1, got {self.eps_start}, {self.eps_end}")
        if self.target_update <= 0:
            raise ValueError(f"target_update must be > 0, got {self.target_update}")
        if self.buffer_size < self.batch_size:
            raise ValueError(f"buffer_size ({self.buffer_size}) must be >= batch_size ({self.batch_size})")
        if not self.share_params and self.algo != "dqn":
            raise ValueError("share_params=False is only supported with algo='dqn'")
        if not isinstance(self.team_reward, bool) or (self.team_reward and self.algo != "dqn"):
            raise ValueError(f"team_reward must be True or False and applies to algo='dqn' only (the mixers always "
                             f"learn the team's summed reward), got {self.team_reward!r} with algo={self.algo!r}")
        if self.recurrent not in ("none", "gru", "lstm"):
            raise ValueError(f"recurrent must be 'none', 'gru' or 'lstm', got {self.recurrent!r}")
        if self.agent_init not in INITS:
            raise ValueError(f"agent_init must be one of {INITS}, got {self.agent_init!r}")
        if self.agent_id_at not in ID_AT:
            raise ValueError(f"agent_id_at must be one of {ID_AT}, got {self.agent_id_at!r}")
        if (self.agent_init, self.agent_id_at) != ("lecun", "features") and (self.algo == "manager"
                                                                            or not self.share_params):
            raise ValueError("agent_init / agent_id_at are for the shared agent networks (share_params=True, "
                             "algo in dqn/vdn/qmix)")
        if self.seq_targets not in ("exact", "shifted"):
            raise ValueError(f"seq_targets must be 'exact' or 'shifted', got {self.seq_targets!r}")
        if self.seq_targets == "shifted" and self.recurrent == "none":
            raise ValueError("seq_targets='shifted' is for recurrent agents (recurrent='gru' or 'lstm')")
        if self.recurrent != "none" and (self.algo == "manager" or not self.share_params):
            raise ValueError("recurrent agents need share_params=True and algo in dqn/vdn/qmix")

    def to_dict(self) -> dict:
        return asdict(self)


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    active: jax.Array
    next_obs: jax.Array
    next_active: jax.Array
    next_mask: jax.Array
    terminated: jax.Array
    first: jax.Array  # obs is the first of an episode (recurrent agents reset here)
    state: Any
    next_state: Any
    extra: Any = None  # what a learner stores beside the transition (GCTDE-UDAN: the groups it acted in)


@struct.dataclass
class Sequence:
    """A stored rollout of one env for recurrent agents: transitions ``[T, ...]`` and the start carry."""

    trans: Transition
    h0: Any


@struct.dataclass
class ValueState(LoopState):
    """The loop state (``hidden``: the recurrent agents' carry; ``first`` always kept) with the target
    network's parameters and the replay buffer."""

    target: Any
    buffer: Any


class ValueTrainer(TrainerBase):
    """A value-based learner bound to one world; see the module docstring."""

    def __init__(self, config: ValueConfig, env: Env):
        if not isinstance(env.action_spec, Discrete):
            raise ValueError(f"{config.algo} needs discrete actions; this world's action spec is {env.action_spec!r}")
        self.setup(config, env)
        cfg = config
        obs_shape = tuple(env.obs_shape)
        self.recurrent = cfg.recurrent != "none"
        layers = cfg.mlp_layers
        if cfg.agent_id_at == "obs" and torso_kind(cfg.torso, obs_shape) != "mlp":
            raise ValueError(f"agent_id_at='obs' needs the MLP torso; torso={cfg.torso!r} on observations "
                             f"{obs_shape} is not")
        shared = dict(kernels=cfg.agent_init, id_at=cfg.agent_id_at)
        if cfg.algo == "manager":
            self.net = ManagerQ(env.num_actions, obs_shape, cfg.torso, cfg.hidden, layers)
        elif self.recurrent:
            self.net = RecurrentQ(env.num_actions, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id, cfg.recurrent,
                                  layers, **shared)
        elif cfg.share_params:
            self.net = AgentQ(env.num_actions, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id, layers, **shared)
        else:
            self.net = PerAgentQ(env.num_actions, obs_shape, self.n, cfg.torso, cfg.hidden, layers)
        self.mixer = QMixer(cfg.mixer_embed, cfg.hyper_embed, cfg.mixer_init_scale) if cfg.algo == "qmix" else None
        # rmsprop with optax's default decay 0.9 (COMA has pymarl's 0.99)
        self.tx = clipped_optimizer(cfg.optimizer, cfg.lr, cfg.max_grad_norm, rmsprop_decay=0.9)
        items = cfg.buffer_size // cfg.rollout_len if self.recurrent else cfg.buffer_size  # sequences or steps
        if items < cfg.batch_size:
            raise ValueError(f"buffer_size={cfg.buffer_size} holds {items} items, fewer than "
                             f"batch_size={cfg.batch_size}")
        self.buffer = fbx.make_item_buffer(max_length=items, min_length=cfg.batch_size,
                                           sample_batch_size=cfg.batch_size, add_sequences=True)

    @property
    def info(self) -> LearnerInfo:
        """Recurrent with ``recurrent`` set; tied to ``n_max`` by agent ids, per-agent networks, the manager's
        joint layers or QMIX's mixer; QMIX reads the global state."""
        cfg = self.config
        slots = cfg.agent_id or not cfg.share_params or cfg.algo in ("manager", "qmix")
        return LearnerInfo(recurrent=self.recurrent, slot_dependent=slots, uses_state=cfg.algo == "qmix",
                           action_specs=frozenset({"discrete"}))

    # ----- networks ---------------------------------------------------------------
    def q_values(self, params, obs, active):
        """Q-values ``[..., n, A]`` of every slot."""
        x = self._prep(obs)
        if self.config.algo == "manager":
            return self.net.apply(params["agent"], x, active)
        return self.net.apply(params["agent"], x)

    def q_step(self, params, carry, obs, first):
        """One step of the recurrent agents: ``(carry, Q [..., n, A])``."""
        return self.net.apply(params["agent"], carry, self._prep(obs), first)

    def _mixer_state(self, obs, state, active):
        x = None if state is not None else self._prep(obs).reshape(*obs.shape[:-len(self.base.obs_shape)], -1)
        return global_state(x, state, active, self.base)

    def mix(self, params, qs, obs, state, active):
        """Team value from per-agent values ``qs [..., n]``."""
        if self.mixer is None:
            return vdn_mix(qs, active)
        return self.mixer.apply(params["mixer"], qs, self._mixer_state(obs, state, active), active)

    # ----- the protocol of the runner ----------------------------------------------
    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> ValueState:
        """The whole runner state of one seed; ``hp`` overrides ``lr``/``gamma`` (traced, for sweeps);
        ``params`` continues from given weights (e.g. the previous stage of a curriculum)."""
        cfg = self.config
        hp, k_net, k_mix, key, env_state, ts = self.begin(key, hp, {"lr": cfg.lr, "gamma": cfg.gamma})
        hidden = self.initial_carry((cfg.num_envs, self.n)) if self.recurrent else None
        if params is None:
            params = self.init_params(k_net, k_mix, jax.tree.map(lambda x: x[0], ts))
        opt = set_hyperparam(self.tx.init(params), learning_rate=hp["lr"])
        first = jnp.ones(cfg.num_envs, bool)
        example = jax.tree.map(lambda x: x[0], self._transition(ts, jnp.zeros((cfg.num_envs, self.n), jnp.int32),
                                                                ts, first, hidden))
        if self.recurrent:
            example = Sequence(trans=jax.tree.map(lambda x: jnp.stack([x] * cfg.rollout_len), example),
                               h0=jax.tree.map(lambda x: x[0], hidden))
        # flashbax's buffer index is weakly typed; a state restored from a checkpoint is not, so a resumed run
        # would compile its programs again: the state is strongly typed from the start
        buffer = jax.tree.map(lambda x: jnp.asarray(x, x.dtype), self.buffer.init(example))
        return self.start_state(ValueState, params=params, target=params, opt=opt, buffer=buffer,
                                env_state=env_state, ts=ts, key=key, hp=hp, hidden=hidden, first=first)

    def initial_carry(self, lead: tuple[int, ...]) -> Any:
        """The recurrent agents' zero carry for ``lead = (*batch, n)`` slots (None for feed-forward agents)."""
        return self.net.initial_carry(lead) if self.recurrent else None

    def init_params(self, k_net: jax.Array, k_mix: jax.Array, ts) -> dict:
        """Fresh network parameters (agents from ``k_net``, mixer from ``k_mix``) from one env's time step."""
        obs1 = self._prep(ts.obs)
        if self.recurrent:
            agent = self.net.init(k_net, self.net.initial_carry((self.n,)), obs1, jnp.asarray(True))
        elif self.config.algo == "manager":
            agent = self.net.init(k_net, obs1, ts.active)
        else:
            agent = self.net.init(k_net, obs1)
        params = {"agent": agent}
        if self.mixer is not None:
            params["mixer"] = self.mixer.init(k_mix, jnp.zeros((self.n,)),
                                              self._mixer_state(ts.obs, ts.state, ts.active), ts.active)
        return params

    def epsilon(self, steps):
        cfg = self.config
        frac = jnp.clip(steps / cfg.eps_steps, 0.0, 1.0)
        if cfg.eps_schedule == "linear":
            return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)
        return cfg.eps_start * (cfg.eps_end / max(cfg.eps_start, 1e-8)) ** frac

    def explore(self, params, ts, key: jax.Array, eps, carry: Any = None, first: jax.Array | None = None
                ) -> tuple[jax.Array, Any]:
        """Epsilon-greedy legal actions ``[E, n]`` and the new carry (None for feed-forward agents); the
        recurrent agents need ``carry`` and ``first``."""
        if self.recurrent:
            carry, q = self.q_step(params, carry, ts.obs, first)
        else:
            q = self.q_values(params, ts.obs, ts.active)
        return epsilon_greedy(key, q, ts.action_mask, eps), carry

    def act(self, params, ts, key: jax.Array, carry: Any = None, first: jax.Array | None = None, *,
            greedy: bool = False) -> tuple[jax.Array, Any]:
        """The protocol's acting: :meth:`explore` with epsilon 0 (``greedy``) or ``eps_end``, from
        :meth:`initial_carry` when ``carry`` is None, every observation first when ``first`` is None."""
        if carry is None:
            carry = self.initial_carry(ts.active.shape)
        if first is None:
            first = jnp.ones(ts.active.shape[:-1], bool)
        return self.explore(params, ts, key, 0.0 if greedy else self.config.eps_end, carry, first)

    def _transition(self, ts, action, nxt, first, hidden=None) -> Transition:
        final = nxt.info["final"]
        return Transition(obs=ts.obs, action=action, reward=nxt.reward, active=ts.active, next_obs=final.obs,
                          next_active=final.active, next_mask=final.action_mask, terminated=nxt.terminated,
                          first=first, state=ts.state, next_state=final.state, extra=self._extra(ts, nxt, hidden))

    def _extra(self, ts, nxt, hidden) -> Any:
        """What to store beside a transition (``hidden``: the agents' carry after acting); nothing here."""
        return None

    def _rollout(self, s: ValueState):
        """Epsilon-greedy acting with the scheduled epsilon; the buffer's items (transitions, or one sequence
        per env with the carry it started from), the mean return of the episodes that ended, how many."""
        eps = self.epsilon(s.steps)

        def act(ts, key, carry, first):
            return *self.explore(s.params, ts, key, eps, carry, first), None

        def keep(ts, action, aux, nxt, carry, first):
            return self._transition(ts, action, nxt, first, carry)

        key, sub = jax.random.split(s.key)
        h0 = s.hidden
        s, trans, ended = self.collect(s, sub, act, keep)
        if self.recurrent:
            items = Sequence(trans=jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trans), h0=h0)
        else:
            items = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), trans)
        return s.replace(key=key), items, ended

    def _unroll(self, params, seq: Sequence, with_next: bool = True, shifted: bool = False):
        """Q of every step ``[B, T, n, A]`` and, without gradient, of every step's own next observation
        (``shifted``: of the next stored step, and the last step's own next observation; ``None`` without
        ``with_next``). One step at a time: on 2 CPU cores the small per-step matmuls run faster inside the
        scan than the same work batched over every step outside it (measured)."""
        tr = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), seq.trans)  # time-major
        no_reset = jnp.zeros_like(tr.first[0])

        def f(carry, x):
            obs, first, nxt = x
            carry, q = self.q_step(params, carry, obs, first)
            if shifted or not with_next:
                return carry, (q, None)
            return carry, (q, jax.lax.stop_gradient(self.q_step(params, carry, nxt, no_reset)[1]))

        nxt = None if shifted or not with_next else tr.next_obs
        carry, (q, q_next) = jax.lax.scan(f, seq.h0, (tr.obs, tr.first, nxt))
        if with_next and shifted:
            last = self.q_step(params, carry, tr.next_obs[-1], no_reset)[1]
            q_next = jax.lax.stop_gradient(jnp.concatenate([q[1:], last[None]], 0))
        batch_major = lambda x: None if x is None else jnp.swapaxes(x, 0, 1)  # noqa: E731
        return batch_major(q), batch_major(q_next)

    def loss(self, params, target, batch, gamma):
        """Masked TD loss of one sampled batch: ``Transition``s ``[B, n, ...]`` or ``Sequence``s ``[B, T, ...]``."""
        cfg = self.config
        ok = None  # [B, T] steps that get a loss (seq_targets="shifted")
        if self.recurrent:
            shifted = cfg.seq_targets == "shifted"
            q, q_next_online = self._unroll(params, batch, with_next=cfg.double_q, shifted=shifted)
            q_next_t = self._unroll(target, batch, shifted=shifted)[1]
            batch = batch.trans
            if shifted:
                ok = shifted_ok(batch.first, batch.terminated)
        else:
            q = self.q_values(params, batch.obs, batch.active)
            q_next_t = self.q_values(target, batch.next_obs, batch.next_active)
            q_next_online = self.q_values(params, batch.next_obs, batch.next_active) if cfg.double_q else None
        act = batch.active.astype(jnp.float32)
        nxt_act = batch.next_active.astype(jnp.float32)
        q_a = taken(q, batch.action)
        q_next = greedy_next(q_next_t, q_next_online, batch.next_mask)
        cont = gamma * (1.0 - batch.terminated.astype(jnp.float32))
        if cfg.algo == "dqn":
            reward = (batch.reward * act).sum(-1, keepdims=True) if cfg.team_reward else batch.reward
            y = reward + cont[..., None] * nxt_act * q_next
            return td_loss(y, q_a, act if ok is None else act * ok[..., None]), q_a
        q_tot = self.mix(params, q_a, batch.obs, batch.state, act)
        q_tot_next = jax.lax.stop_gradient(
            self.mix(target, q_next, batch.next_obs, batch.next_state, nxt_act))
        y = (batch.reward * act).sum(-1) + cont * q_tot_next
        return td_loss(y, q_tot, act.max(-1) if ok is None else act.max(-1) * ok), q_a

    @staticmethod
    def q_metric(q_a, batch) -> jax.Array:
        """The ``q`` metric of a batch: the mean of ``q_a`` (the loss's aux, the taken actions' Q
        ``[B, n]`` or ``[B, T, n]``) over the batch's active slots (padding slots do not count)."""
        return masked_mean(q_a, (batch.trans if isinstance(batch, Sequence) else batch).active)

    def update(self, s: ValueState) -> tuple[ValueState, dict]:
        """One update: rollout, store, ``grad_steps`` gradient steps, target update."""
        cfg = self.config
        s, trans, ended = self._rollout(self.anneal(s))
        buffer = self.buffer.add(s.buffer, trans)
        steps = s.steps + self.steps_per_update
        ready = self.buffer.can_sample(buffer) & (steps >= cfg.learning_starts)

        def learn(carry, key):
            params, opt = carry
            batch = self.buffer.sample(buffer, key).experience
            (loss, q), grads = jax.value_and_grad(self.loss, has_aux=True)(params, s.target, batch, s.hp["gamma"])
            updates, new_opt = self.tx.update(grads, opt, params)
            new_params = optax.apply_updates(params, updates)
            keep = lambda a, b: jax.tree.map(lambda x, y: jnp.where(ready, x, y), a, b)  # noqa: E731
            return (keep(new_params, params), keep(new_opt, opt)), (loss, self.q_metric(q, batch))

        key, sub = jax.random.split(s.key)
        if cfg.grad_steps == 1:
            (params, opt), (loss, qmean) = learn((s.params, s.opt), sub)
        else:
            (params, opt), (loss, qmean) = jax.lax.scan(learn, (s.params, s.opt), jax.random.split(sub, cfg.grad_steps))
        update = s.update + 1
        if cfg.target_update > 1:
            copy = ready & (update % int(cfg.target_update) == 0)
            target = jax.tree.map(lambda t, p: jnp.where(copy, p, t), s.target, params)
        else:
            tau = jnp.where(ready, cfg.target_update, 0.0)
            target = optax.incremental_update(params, s.target, tau)
        s, common = self.advance(s, ended, params=params, target=target, opt=opt, buffer=buffer, key=key)
        metrics = {"loss": jnp.where(ready, loss.mean(), 0.0), "q": jnp.where(ready, qmean.mean(), 0.0), **common,
                   "epsilon": self.epsilon(steps).astype(jnp.float32)}
        return s, metrics


def shifted_ok(first: jax.Array, terminated: jax.Array) -> jax.Array:
    """``[B, T]`` 1 where a step of stored sequences can bootstrap from the next stored step, 0 at a
    time-limit end before the last step (its own next observation is not in the sequence)."""
    cut = first[:, 1:] & ~terminated[:, :-1]
    return jnp.concatenate([~cut, jnp.ones_like(cut[:, :1])], 1).astype(jnp.float32)


def epsilon_greedy(key: jax.Array, q: jax.Array, mask: jax.Array, eps) -> jax.Array:
    """Legal actions ``[...]``: uniform among the legal ones with probability ``eps``, else the best."""
    q = jnp.where(mask, q, -jnp.inf)
    k1, k2 = jax.random.split(key)
    count = mask.sum(-1)
    pick = (jax.random.uniform(k2, count.shape) * count).astype(jnp.int32)
    rand = jnp.argmax(jnp.cumsum(mask, -1) > pick[..., None], -1)
    explore = jax.random.uniform(k1, count.shape) < eps
    return jnp.where(explore, rand, jnp.argmax(q, -1)).astype(jnp.int32)


def make_train(config: ValueConfig, env: Env) -> ValueTrainer:
    """The value-based learner of ``config.algo`` on ``env``."""
    return ValueTrainer(config, env)

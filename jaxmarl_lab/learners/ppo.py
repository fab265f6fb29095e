"""PPO with parameter sharing: IPPO (local critic) and MAPPO (centralised critic).

``make_train(config, env)`` returns a :class:`PPOTrainer`, a learner of the protocol
(:class:`~jaxmarl_lab.learners.protocol.Trainer`), so it shares the sweep, host loop, checkpoints and
CLI with the value learners. One update = a rollout of ``rollout_len`` steps in
``num_envs`` envs, GAE that bootstraps truncated episodes from their true last
observation and stops at terminations and at agents that leave, then ``epochs``
passes of ``minibatches`` clipped-surrogate steps.

* actor: one distribution per leaf of the world's action spec (``env.action_spec``):
  categorical over the legal actions for ``Discrete`` (the action mask enters the
  logits; discrete worlds use :class:`Actor`, exactly as before specs existed), a
  diagonal Gaussian with a learned state-independent log-std for ``Box``; a mixed spec
  (a dict) gets one head per leaf on a shared torso (:class:`SpecActor`), its
  log-probability and entropy are the sums over the leaves, and the action mask goes to
  its one ``Discrete`` leaf. Gaussian samples are stored and scored unclipped and
  clipped to the Box bounds only when sent to the world (no tanh squashing). The rollout
  stores the action tree; greedy actions are the argmax / the (clipped) mean;
* critic: IPPO ``V(o_i)``; MAPPO ``V(s, o_i)`` with the world's global state, or the
  masked mean of all agents' observations when the world has none;
* every loss and statistic is a mean over the active slots only; advantages are
  standardised over active slots per minibatch; clipped value loss; entropy bonus;
  linear learning-rate annealing;
* ``reward_alpha`` mixes each agent's reward as ``alpha * own + (1 - alpha) * team mean``;
* ``norm_obs``: the actor's and critic's inputs (observations cast to float first, so
  ``uint8`` grids too; MAPPO's critic input ``[state | obs]`` has statistics of its own) are
  standardised per feature with masked running statistics
  (:class:`~jaxmarl_lab.learners.onpolicy.RunningStats`) and clipped to +-10. The statistics
  start from the active slots of the first reset, are fixed during an update (its rollout
  and its loss see the same inputs, so the first epoch's ratio is 1) and take in the rollout's
  active slots after its gradient steps. They live in ``params["norm"]`` (not trained), so
  greedy evaluation, checkpoints and curricula use them with the weights;
* ``norm_value``: the critic learns normalised returns (a simple value normalisation, no
  PopArt output correction): before the gradient steps the running statistics of the
  rollout's returns over the active slots are updated; the targets and the old values of the
  clipped value loss are normalised with them, and the critic's output is de-normalised for
  GAE. ``value_loss`` is then reported in normalised units;
* ``recurrent="gru"``: a GRU actor and a separate GRU critic (:class:`RecurrentActor`,
  :class:`RecurrentCritic`: torso -> agent id -> GRU -> head, no shared torso, as MAPPO's
  separate actor and critic RNNs). Their hidden states are reset where an episode starts,
  carried across rollouts in the trainer state, and stored at the start of every rollout;
  the loss re-unrolls both networks over each env's whole rollout from that stored state
  (minibatches split over envs, not time steps, so ``num_envs`` must be divisible by
  ``minibatches``). Truncated episodes bootstrap from the critic stepped once more on
  their true last observation. Greedy evaluation carries the actor's hidden state;
* ``self_play=K`` (feed-forward, a two-team world whose teams are alike, ``env.symmetric``): the other team
  is driven by this learner's own policy (:meth:`PPOTrainer.opponent_policy`, sampled) with parameters from a
  pool of the ``K`` newest snapshots, ml-agents' ghost trainer without its team changes: every
  ``self_play_save`` env-steps the current policy goes into the pool; every ``self_play_swap`` env-steps each
  env draws its opponent, the current policy with probability ``self_play_latest``, else a snapshot of the
  pool uniformly (ml-agents draws one opponent for all envs). The world's own ``opponent`` is kept for
  evaluation (``base``), so a test measures the learner against a fixed reference.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs_jax.core import Discrete, Env, mask_size
from envs_jax.teams import PolicyOpponent
from jaxmarl_lab import demos
from jaxmarl_lab.learners.common import LoopState, TrainerBase, global_state, set_hyperparam
from jaxmarl_lab.learners.losses import bc_loss, ppo_loss
from jaxmarl_lab.learners.onpolicy import (
    RunningStats,
    agent_ends,
    denormalise,
    gae,
    mix_rewards,
    normalise,
    running_stats,
    update_stats,
)
from jaxmarl_lab.learners.protocol import LearnerInfo
from jaxmarl_lab.networks.policy import (
    NEG,
    Actor,
    Categorical,
    Critic,
    RecurrentActor,
    RecurrentCritic,
    SpecActor,
    clip_to_spec,
    entropy,
    first_step,
    log_prob,
    mask_dists,
    mode,
    sample,
)

ALGOS = ("ippo", "mappo")
RECURRENT = ("none", "gru")
TRAINED = ("actor", "critic")  # the entries of params the optimiser updates ("norm" is not trained)


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of IPPO/MAPPO (MAPPO-repository-like defaults)."""

    algos: ClassVar[tuple[str, ...]] = ALGOS  # the algorithms of this config class
    algo: str = "ippo"
    num_envs: int = 16
    rollout_len: int = 32
    total_steps: int = 200_000
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    lr: float = 5e-4
    anneal_lr: bool = True
    max_grad_norm: float = 0.5
    clip_value: bool = True
    hidden: int = 64
    torso: str = "auto"
    critic_torso: str = ""  # the critic's torso where it differs from the actor's ("mlp:32,256,256,32")
    agent_id: bool = True
    reward_alpha: float = 1.0
    log_std_init: float = 0.0  # initial log-std of the Gaussian heads (Box actions)
    norm_obs: bool = False  # standardise actor/critic inputs with masked running statistics
    norm_value: bool = False  # the critic learns returns standardised with masked running statistics
    recurrent: str = "none"  # none | gru: GRU actor and critic, re-unrolled over each env's rollout
    bc_demos: str = ""  # behaviour cloning from this demonstrations file (jaxmarl_lab.demos); "" for none
    bc_strength: float = 0.5  # BC's learning rate as a fraction of lr (bc_combined: the BC loss's weight)
    bc_steps: int = 0  # env-steps over which the strength anneals linearly to 0 (0: constant)
    bc_epochs: int = 3  # BC steps per update: bc_epochs x bc_minibatches Adam steps on bc_batch random demo rows
    bc_minibatches: int = 4
    bc_batch: int = 64
    bc_combined: bool = False  # one loss, RL + strength x BC, instead of ml-agents' separate BC step
    self_play: int = 0  # self-play: past policies kept as opponents (ml-agents' window); 0: the world's own opponent
    self_play_save: int = 20_000  # env-steps between snapshots of the policy into that pool (ml-agents' save_steps)
    self_play_swap: int = 2_000  # env-steps between draws of every env's opponent (ml-agents' swap_steps)
    self_play_latest: float = 0.5  # chance that a draw is the current policy (play_against_latest_model_ratio)

    def __post_init__(self) -> None:
        if self.algo not in self.algos:
            raise ValueError(f"algo must be one of {self.algos}, got {self.algo!r}")
        for f in ("num_envs", "rollout_len", "total_steps", "epochs", "minibatches", "hidden", "bc_epochs",
                  "bc_minibatches", "bc_batch", "self_play_save", "self_play_swap"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        if not isinstance(self.self_play, int) or self.self_play < 0:
            raise ValueError(f"self_play must be an integer >= 0 (past policies kept), got {self.self_play!r}")
        if (self.num_envs * self.rollout_len) % self.minibatches:
            raise ValueError(f"num_envs * rollout_len ({self.num_envs * self.rollout_len}) must be divisible by "
                             f"minibatches ({self.minibatches})")
        for f, lo, hi in (("gamma", 0, 1), ("gae_lambda", 0, 1), ("reward_alpha", 0, 1), ("self_play_latest", 0, 1)):
            if not lo <= getattr(self, f) <= hi:
                raise ValueError(f"{f} must be in [{lo}, {hi}], got {getattr(self, f)}")
        if self.lr <= 0 or self.clip <= 0:
            raise ValueError(f"lr and clip must be > 0, got lr={self.lr}, clip={self.clip}")
        for f in ("norm_obs", "norm_value"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{f} must be True or False, got {getattr(self, f)!r}")
        if self.recurrent not in RECURRENT:
            raise ValueError(f"recurrent must be one of {RECURRENT}, got {self.recurrent!r}")
        if self.bc_strength < 0 or self.bc_steps < 0:
            raise ValueError(f"bc_strength and bc_steps must be >= 0, got {self.bc_strength}, {self.bc_steps}")
        if (self.bc_demos or self.self_play) and self.recurrent != "none":
            raise ValueError("behaviour cloning (bc_demos) and self-play are for feed-forward actors, not "
                             "recurrent='gru'")
        if self.recurrent != "none" and self.num_envs % self.minibatches:
            raise ValueError(f"recurrent PPO splits minibatches over envs: num_envs ({self.num_envs}) must be "
                             f"divisible by minibatches ({self.minibatches})")

    def to_dict(self) -> dict:
        return asdict(self)


@struct.dataclass
class Rollout:
    obs: jax.Array
    state: Any
    action: Any  # the action tree of the spec (unclipped samples)
    mask: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    active: jax.Array
    adv: jax.Array
    ret: jax.Array
    first: Any = None  # [T, E] the obs starts an episode (recurrent only)
    h0: Any = None  # {"actor", "critic"}: [E, n, H] hidden states at the rollout's start (recurrent only)


@struct.dataclass
class PPOState(LoopState):
    """The loop state; ``hidden`` holds ``{"actor", "critic"}`` carries ``[E, n, H]`` and ``first`` the
    episode starts of recurrent networks (both None otherwise); ``bc_opt`` the BC optimiser's state (None
    without a separate BC step)."""

    bc_opt: Any = None
    pool: Any = None  # self-play: {"params": the past policies [self_play, ...], "count": snapshots taken}


def masked_logits(logits, mask):
    return jnp.where(mask, logits, NEG)


class PPOTrainer(TrainerBase):
    """IPPO/MAPPO bound to one world; see the module docstring."""

    def __init__(self, config: PPOConfig, env: Env):
        self.setup(config, env)
        cfg = config
        self.recurrent = cfg.recurrent != "none"
        obs_shape = tuple(env.obs_shape)
        self.spec = env.action_spec
        if mask_size(self.spec) != env.num_actions:
            raise ValueError(f"{env.name}: num_actions={env.num_actions} does not match its action spec {self.spec!r}")
        self.discrete = isinstance(self.spec, Discrete)
        if self.recurrent:
            self.actor = RecurrentActor(self.spec, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id, cfg.log_std_init)
        elif self.discrete:
            self.actor = Actor(env.num_actions, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id)
        else:
            self.actor = SpecActor(self.spec, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id, cfg.log_std_init)
        critic_cls = RecurrentCritic if self.recurrent else Critic
        if cfg.algo == "mappo":
            s = int(np.prod(env.state_shape)) if env.state_shape else int(np.prod(obs_shape))
            self.critic_shape = (s + int(np.prod(obs_shape)),)
            self.critic = critic_cls(self.critic_shape, cfg.critic_torso or "mlp", cfg.hidden, cfg.agent_id)
        else:
            self.critic_shape = obs_shape
            self.critic = critic_cls(obs_shape, cfg.critic_torso or cfg.torso, cfg.hidden, cfg.agent_id)
        # without agent ids the feed-forward networks act on each (sample, agent) row alone: apply them on 2-D
        # inputs (faster gradients on CPU, same values); the Gaussian heads' shared log-std keeps SpecActor as is
        self.flat_actor = not self.recurrent and not cfg.agent_id and self.discrete
        self.flat_critic = not self.recurrent and not cfg.agent_id
        total = self.num_updates * cfg.epochs * cfg.minibatches
        self.total_grad_steps = total

        def make_opt(learning_rate):
            return optax.adam(learning_rate, eps=1e-5)

        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                              optax.inject_hyperparams(make_opt)(learning_rate=cfg.lr))
        # behaviour cloning: the demonstrations (constants of the programs) and, for ml-agents' separate step, its
        # own Adam on the actor
        self.demos = jax.tree.map(jnp.asarray, demos.load(cfg.bc_demos, env)) if cfg.bc_demos else None
        self.bc_tx = self.tx if self.demos is not None and not cfg.bc_combined else None
        self.self_play = False
        if cfg.self_play:
            self._train_against_self(env)

    def _train_against_self(self, env: Env) -> None:
        """Train in ``env`` with its other team driven by the pool of past policies (:meth:`_draw_opponents`)."""
        if not callable(getattr(env, "against", None)) or not getattr(env, "symmetric", False):
            raise ValueError(f"self_play needs a two-team world whose teams are alike (envs_jax.teams, symmetric); "
                             f"{env.name} is not")
        like = {"actor": jax.eval_shape(self.actor.init, jax.random.key(0),
                                        jnp.zeros((self.n, *env.obs_shape), jnp.float32))}
        if self.config.norm_obs:
            like["norm"] = {"obs": jax.eval_shape(lambda: running_stats(tuple(env.obs_shape)))}
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), like)  # a stand-in until init sets the pool's
        self.train_in(env.against(PolicyOpponent(self.opponent_policy(), zeros)))
        self.self_play = True
        self.save_every = max(1, round(self.config.self_play_save / self.steps_per_update))
        self.swap_every = max(1, round(self.config.self_play_swap / self.steps_per_update))

    @property
    def info(self) -> LearnerInfo:
        """Recurrent with ``recurrent="gru"``; tied to ``n_max`` by agent ids, or (MAPPO) by a global state
        input, whose size may scale with the slots; MAPPO's critic reads the global state."""
        cfg = self.config
        mappo = cfg.algo == "mappo"
        return LearnerInfo(recurrent=self.recurrent,
                           slot_dependent=cfg.agent_id or (mappo and self.base.state_shape is not None),
                           uses_state=mappo, action_specs=frozenset({"discrete", "box", "mixed"}))

    # ----- networks -------------------------------------------------------------------
    def critic_input(self, obs, state, active):
        """Per-agent critic inputs: the observation (IPPO) or ``[state | own obs]`` (MAPPO), before
        normalisation."""
        x = self._prep(obs)
        if self.config.algo == "ippo":
            return x
        flat = x.reshape(*x.shape[: -len(self.base.obs_shape)], -1)  # [..., n, F]
        g = global_state(flat, state, active, self.base)
        g = jnp.broadcast_to(g[..., None, :], (*flat.shape[:-1], g.shape[-1]))
        return jnp.concatenate([g, flat], -1)

    def _critic_stats_key(self) -> str:
        return "obs" if self.config.algo == "ippo" else "critic"

    def actor_input(self, params, obs):
        """The actor's input: float observations, standardised when ``norm_obs``."""
        x = self._prep(obs)
        return normalise(params["norm"]["obs"], x) if self.config.norm_obs else x

    def critic_in(self, params, obs, state, active):
        """The critic's input: :meth:`critic_input`, standardised when ``norm_obs``."""
        x = self.critic_input(obs, state, active)
        return normalise(params["norm"][self._critic_stats_key()], x) if self.config.norm_obs else x

    def _dists(self, out, mask):
        if not self.recurrent and self.discrete:
            return Categorical.from_logits(masked_logits(out, mask))
        return mask_dists(out, mask)

    @staticmethod
    def _per_row(net, params, x, in_ndim: int):
        """``net.apply(params, x)`` on ``x [..., *in]`` with the leading axes flattened into one and restored.
        Only for networks that act on each row alone (feed-forward, no agent ids): XLA on CPU differentiates
        2-D matmuls ~30% faster than the same matmuls with a ``[batch, agent]`` pair of leading axes."""
        lead = x.shape[: x.ndim - in_ndim]
        out = net.apply(params, x.reshape(-1, *x.shape[x.ndim - in_ndim:]))
        return out.reshape(*lead, *out.shape[1:])

    def _actor_out(self, params, x):
        if self.flat_actor:
            return self._per_row(self.actor, params["actor"], x, len(self.base.obs_shape))
        return self.actor.apply(params["actor"], x)

    def _critic_out(self, params, x):
        if self.flat_critic:
            return self._per_row(self.critic, params["critic"], x, len(self.critic_shape))
        return self.critic.apply(params["critic"], x)

    def policy(self, params, obs, mask):
        """Action distributions of the spec's structure (feed-forward); the mask enters the Discrete leaf."""
        return self._dists(self._actor_out(params, self.actor_input(params, obs)), mask)

    def policy_step(self, params, carry, obs, mask, first):
        """One step of the recurrent actor: ``(carry, distributions)``."""
        carry, out = self.actor.apply(params["actor"], carry, self.actor_input(params, obs)[None],
                                      jnp.asarray(first)[None])
        return carry, self._dists(first_step(out), mask)

    def _denorm_value(self, params, v):
        return denormalise(params["norm"]["ret"], v) if self.config.norm_value else v

    def value(self, params, obs, state, active):
        """Values ``[..., n]`` of the feed-forward critic (de-normalised when ``norm_value``)."""
        return self._denorm_value(params, self._critic_out(params, self.critic_in(params, obs, state, active)))

    def value_step(self, params, carry, obs, state, active, first, raw: bool = False):
        """One step of the recurrent critic: ``(carry, values)`` (``raw``: as the network outputs them)."""
        x = self.critic_in(params, obs, state, active)
        carry, v = self.critic.apply(params["critic"], carry, x[None], jnp.asarray(first)[None])
        return carry, (v[0] if raw else self._denorm_value(params, v[0]))

    def initial_carry(self, lead: tuple[int, ...]) -> dict | None:
        """Zero hidden states of the recurrent actor and critic for ``lead = (*batch, n)`` slots (None for
        feed-forward networks)."""
        if not self.recurrent:
            return None
        return {"actor": self.actor.initial_carry(lead), "critic": self.critic.initial_carry(lead)}

    @staticmethod
    def trained(params) -> dict:
        """The entries of ``params`` the optimiser updates (the networks, not the normalisation statistics)."""
        return {k: params[k] for k in TRAINED}

    # ----- runner protocol --------------------------------------------------------------
    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> PPOState:
        """Runner state of one seed; ``hp`` overrides ``lr``/``gamma`` (traced); ``params`` continues from given
        weights."""
        cfg = self.config
        hp, k_a, k_c, key, env_state, ts = self.begin(key, hp, {"lr": cfg.lr}, ("gamma",))
        if params is None:
            ts1 = jax.tree.map(lambda x: x[0], ts)  # one env's first time step
            if self.recurrent:
                h1, first1 = self.initial_carry((self.n,)), jnp.ones((1,), bool)  # a one-step sequence
                crit1 = self.critic_input(ts1.obs, ts1.state, ts1.active)
                params = {"actor": self.actor.init(k_a, h1["actor"], self._prep(ts1.obs)[None], first1),
                          "critic": self.critic.init(k_c, h1["critic"], crit1[None], first1)}
            else:
                params = {"actor": self.actor.init(k_a, self._prep(ts1.obs)), "critic": self.init_critic(k_c, ts1)}
        if (cfg.norm_obs or cfg.norm_value) and "norm" not in params:
            params = {**params, "norm": self.init_norm(ts)}
        opt = set_hyperparam(self.tx.init(self.trained(params)), learning_rate=hp["lr"])
        hidden = self.initial_carry((cfg.num_envs, self.n)) if self.recurrent else None
        first = jnp.ones(cfg.num_envs, bool) if self.recurrent else None
        bc_opt = None if self.bc_tx is None else self.bc_tx.init(params["actor"])
        pool = None
        if self.self_play:  # the pool starts as the initial policy, which every env plays first
            policy = self.policy_params(params)
            pool = {"params": jax.tree.map(lambda x: jnp.broadcast_to(x, (cfg.self_play, *x.shape)), policy),
                    "count": jnp.ones((), jnp.int32)}
            env_state = jax.vmap(self.env.with_opponent_params, in_axes=(0, None))(env_state, policy)
        return self.start_state(PPOState, params=params, opt=opt, env_state=env_state, ts=ts, key=key, hp=hp,
                                hidden=hidden, first=first, bc_opt=bc_opt, pool=pool)

    def init_critic(self, key: jax.Array, ts: Any) -> Any:
        """The feed-forward critic's parameters, built on one env's time step ``ts``."""
        return self.critic.init(key, self.critic_input(ts.obs, ts.state, ts.active))

    def init_norm(self, ts) -> dict:
        """Normalisation statistics: those of the inputs from the active slots of the time steps ``ts``
        (``[E, n, ...]``, the first reset) when ``norm_obs``, empty ones for the returns when ``norm_value``."""
        cfg = self.config
        norm: dict[str, RunningStats] = {}
        if cfg.norm_obs:
            norm["obs"] = update_stats(running_stats(tuple(self.base.obs_shape)), self._prep(ts.obs), ts.active)
            if cfg.algo == "mappo":
                norm["critic"] = update_stats(running_stats(self.critic_shape),
                                              self.critic_input(ts.obs, ts.state, ts.active), ts.active)
        if cfg.norm_value:
            norm["ret"] = running_stats(())
        return norm

    def env_action(self, action: Any) -> Any:
        """The sampled actions with their Box leaves clipped to the spec's bounds."""
        return clip_to_spec(self.spec, action)

    def _rollout(self, s: PPOState):
        """Sampled actions of the behaviour policy with their log-probabilities and values, then the
        GAE advantages and returns; ``(state, Rollout [T, E, ...], mean return of ended episodes, how many)``."""
        cfg = self.config

        def act(ts, key, hidden, first):
            if self.recurrent:
                h_a, dist = self.policy_step(s.params, hidden["actor"], ts.obs, ts.action_mask, first)
                h_c, value = self.value_step(s.params, hidden["critic"], ts.obs, ts.state, ts.active, first)
                hidden = {"actor": h_a, "critic": h_c}
            else:
                dist = self.policy(s.params, ts.obs, ts.action_mask)
                value = self.value(s.params, ts.obs, ts.state, ts.active)
            action = sample(dist, key)
            return action, hidden, {"logp": log_prob(dist, action), "value": value}

        def keep(ts, action, aux, nxt, hidden, first):
            out = {**self.record(ts, action, nxt), **aux}
            final = out["final"]
            if self.recurrent:  # the value of this step's own next (true last) observation, same episode
                out["next_value"] = self.value_step(s.params, hidden["critic"], final.obs, final.state, final.active,
                                                    jnp.zeros_like(first))[1]
                out["first"] = first
            return out

        key, sub = jax.random.split(s.key)
        h0 = s.hidden
        s, tr, ended = self.collect(s, sub, act, keep)
        final = tr["final"]
        if self.recurrent:
            next_value = tr["next_value"]
        else:
            next_value = self.value(s.params, final.obs, final.state, final.active)
        active = tr["active"]
        terminal, cut = (x.astype(jnp.float32) for x in agent_ends(active, final.active, tr["terminated"], tr["done"]))
        reward = mix_rewards(tr["reward"], active, cfg.reward_alpha)
        adv, ret = gae(reward, tr["value"], next_value, terminal, cut, s.hp.get("gamma", cfg.gamma),
                       cfg.gae_lambda)
        batch = Rollout(obs=tr["obs"], state=tr["state"], action=tr["action"], mask=tr["mask"], logp=tr["logp"],
                        value=tr["value"], reward=reward, active=active, adv=adv, ret=ret,
                        first=tr.get("first"), h0=h0)
        return s.replace(key=key), batch, ended

    def _unroll(self, params, mb: Rollout):
        """Log-probabilities of the taken actions, entropies and raw values ``[T, B, n]`` of a recurrent
        minibatch (time-major ``[T, B, ...]``), both networks unrolled from the stored ``mb.h0`` (the
        torsos batched over the steps, only the GRU cells in a scan)."""
        _, out = self.actor.apply(params["actor"], mb.h0["actor"], self.actor_input(params, mb.obs), mb.first)
        dist = mask_dists(out, mb.mask)
        _, v = self.critic.apply(params["critic"], mb.h0["critic"],
                                 self.critic_in(params, mb.obs, mb.state, mb.active), mb.first)
        return log_prob(dist, mb.action), entropy(dist), v

    def loss(self, params, mb: Rollout):
        """Clipped PPO loss of a minibatch over its active slots: ``[B, n, ...]`` (feed-forward) or
        time-major ``[T, B, n, ...]`` with ``first`` and ``h0`` (recurrent)."""
        cfg = self.config
        if self.recurrent:
            logp, ent, v = self._unroll(params, mb)
        else:
            dist = self.policy(params, mb.obs, mb.mask)
            logp, ent = log_prob(dist, mb.action), entropy(dist)
            v = self._critic_out(params, self.critic_in(params, mb.obs, mb.state, mb.active))
        ret, old = mb.ret, mb.value  # the critic's space: normalised returns and old values when norm_value
        if cfg.norm_value:
            st = params["norm"]["ret"]
            ret, old = normalise(st, ret, clip=None), normalise(st, old, clip=None)
        return ppo_loss(logp, ent, v, mb.logp, old, mb.adv, ret, mb.active, clip=cfg.clip, clip_value=cfg.clip_value,
                        vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef)

    def _minibatches(self, batch: Rollout, key: jax.Array) -> Rollout:
        """One epoch's minibatches ``[M, ...]``: time steps and envs shuffled together (feed-forward,
        ``[M, T*E/M, n, ...]``) or whole env rollouts (recurrent, ``[M, T, E/M, n, ...]``)."""
        m = self.config.minibatches
        if not self.recurrent:
            flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), batch)  # [T*E, n, ...]
            perm = jax.random.permutation(key, flat.active.shape[0])
            return jax.tree.map(lambda x: x[perm].reshape(m, -1, *x.shape[1:]), flat)
        e = batch.active.shape[1]
        perm = jax.random.permutation(key, e)

        def time_major(x):  # [T, E, ...] -> [M, T, E/M, ...]
            x = x[:, perm].reshape(x.shape[0], m, e // m, *x.shape[2:])
            return jnp.swapaxes(x, 0, 1)

        h0 = jax.tree.map(lambda x: x[perm].reshape(m, e // m, *x.shape[1:]), batch.h0)
        return jax.tree.map(time_major, batch.replace(h0=None)).replace(h0=h0)

    def learn(self, params, opt, batch: Rollout, key: jax.Array, bc: tuple[jax.Array, jax.Array] | None = None):
        """The learning half of an update on a time-major rollout ``[T, E, ...]``: the return statistics
        take in the rollout's active slots (``norm_value``), ``epochs`` passes of ``minibatches``
        gradient steps, then the input statistics take in its active slots (``norm_obs``). ``bc = (key,
        weight)``: every step's loss adds ``weight`` x the BC loss of fresh demonstration rows (``bc_combined``).
        Returns ``(params, opt, info)``."""
        cfg = self.config
        if cfg.norm_value:
            params = {**params, "norm": {**params["norm"],
                                         "ret": update_stats(params["norm"]["ret"], batch.ret, batch.active)}}

        def total_loss(params, mb, demo):
            loss, aux = self.loss(params, mb)
            if demo is None:
                return loss, aux
            bc_l = self.bc_loss(params, demo)
            return loss + bc[1] * bc_l, {**aux, "bc_loss": bc_l}

        def epoch(carry, xs):
            params, opt = carry
            key, demo = xs

            def mb_step(carry, xs):
                params, opt = carry
                mb, demo = xs
                trained = self.trained(params)
                (loss, aux), grads = jax.value_and_grad(lambda p: total_loss({**params, **p}, mb, demo),
                                                        has_aux=True)(trained)
                updates, opt = self.tx.update(grads, opt, trained)
                return ({**params, **optax.apply_updates(trained, updates)}, opt), {"loss": loss, **aux}

            return jax.lax.scan(mb_step, (params, opt), (self._minibatches(batch, key), demo))

        demo = None if bc is None else self.demo_batches(bc[0], (cfg.epochs, cfg.minibatches))
        (params, opt), info = jax.lax.scan(epoch, (params, opt), (jax.random.split(key, cfg.epochs), demo))
        if cfg.norm_obs:
            norm = dict(params["norm"])
            norm["obs"] = update_stats(norm["obs"], self._prep(batch.obs), batch.active)
            if cfg.algo == "mappo":
                norm["critic"] = update_stats(norm["critic"], self.critic_input(batch.obs, batch.state, batch.active),
                                              batch.active)
            params = {**params, "norm": norm}
        return params, opt, info

    def update(self, s: PPOState) -> tuple[PPOState, dict]:
        """One update: rollout and GAE, ``epochs`` x ``minibatches`` gradient steps (the learning rate annealed
        with ``anneal_lr``), then, with demonstrations, ml-agents' separate BC step (:meth:`bc_update`), or the
        BC loss in every gradient step's (``bc_combined``)."""
        cfg = self.config
        if self.self_play:
            s = self._draw_opponents(s)
        s, batch, ended = self._rollout(self.anneal(s))
        key, sub = jax.random.split(s.key)
        bc = None
        if self.demos is not None:
            sub, k_bc = jax.random.split(sub)
            bc = (k_bc, self.bc_weight(s.steps))
        params, opt, info = self.learn(s.params, s.opt, batch, sub, bc if cfg.bc_combined else None)
        bc_opt = s.bc_opt
        if self.bc_tx is not None:
            params, bc_opt, bc_info = self.bc_update(params, bc_opt, bc[0], s.hp["lr"] * bc[1])
            info = {**info, **bc_info}
        if bc is not None:
            info = {**info, "bc_weight": bc[1]}
        s, common = self.advance(s, ended, params=params, opt=opt, key=key, bc_opt=bc_opt)
        return s, {**{k: v.mean() for k, v in info.items()}, **common}

    # ----- self-play --------------------------------------------------------------------
    def policy_params(self, params: dict) -> dict:
        """The entries of ``params`` the policy reads: the actor and, with ``norm_obs``, the observation
        statistics (what a self-play opponent carries)."""
        out = {"actor": params["actor"]}
        if self.config.norm_obs:
            out["norm"] = {"obs": params["norm"]["obs"]}
        return out

    def opponent_policy(self, greedy: bool = False) -> Any:
        """This learner's policy as a :class:`~envs_jax.teams.PolicyOpponent`'s ``apply_fn(params, obs,
        action_mask, key)``: sampled (``greedy``: the argmax / mean) actions, Box leaves clipped; ``params``
        as :meth:`policy_params` gives them (or whole parameters)."""

        def apply(params, obs, mask, key):
            dist = self.policy(params, obs, mask)
            return clip_to_spec(self.spec, mode(dist) if greedy else sample(dist, key))

        return apply

    def _draw_opponents(self, s: PPOState) -> PPOState:
        """Self-play at the start of an update: every ``save_every`` updates the policy goes into the pool (the
        oldest of ``self_play`` out); every ``swap_every`` updates each env draws its opponent: the current
        policy with probability ``self_play_latest``, else one of the pool's uniformly (ml-agents draws one
        opponent for every env at a time)."""
        cfg = self.config
        policy, pool = self.policy_params(s.params), s.pool
        save = (s.update > 0) & (s.update % self.save_every == 0)
        slot = pool["count"] % cfg.self_play
        stored = jax.tree.map(lambda past, p: past.at[slot].set(jnp.where(save, p, past[slot])), pool["params"],
                              policy)
        count = pool["count"] + save.astype(jnp.int32)
        key, k_latest, k_past = jax.random.split(s.key, 3)
        latest = jax.random.uniform(k_latest, (cfg.num_envs,)) < cfg.self_play_latest
        past = jax.random.randint(k_past, (cfg.num_envs,), 0, jnp.minimum(count, cfg.self_play))
        drawn = jax.tree.map(lambda old, p: jnp.where(latest.reshape(-1, *(1,) * p.ndim), p[None], old[past]),
                             stored, policy)
        env_state = jax.lax.cond(s.update % self.swap_every == 0,
                                 lambda: jax.vmap(self.env.with_opponent_params)(s.env_state, drawn),
                                 lambda: s.env_state)
        return s.replace(key=key, env_state=env_state, pool={"params": stored, "count": count})

    # ----- behaviour cloning ----------------------------------------------------------
    def bc_weight(self, steps: jax.Array) -> jax.Array:
        """The BC strength after ``steps`` env-steps: ``bc_strength``, annealed linearly to 0 over ``bc_steps``."""
        cfg = self.config
        if cfg.bc_steps == 0:
            return jnp.asarray(cfg.bc_strength, jnp.float32)
        return cfg.bc_strength * jnp.clip(1.0 - steps.astype(jnp.float32) / cfg.bc_steps, 0.0, 1.0)

    def demo_batches(self, key: jax.Array, lead: tuple[int, ...]) -> dict:
        """``lead`` minibatches of ``bc_batch`` demonstration rows drawn uniformly (``[*lead, bc_batch, n, ...]``),
        each with a key of its own for the Gaussian samples of the BC loss."""
        k_idx, k_s = jax.random.split(key)
        rows = self.demos["active"].shape[0]
        idx = jax.random.randint(k_idx, (*lead, self.config.bc_batch), 0, rows)
        keys = jax.random.split(k_s, int(np.prod(lead))).reshape(lead)
        return {**jax.tree.map(lambda x: x[idx], self.demos), "key": keys}

    def bc_loss(self, params, demo: dict) -> jax.Array:
        """The BC loss of the actor on demonstration rows (:func:`~jaxmarl_lab.learners.losses.bc_loss`)."""
        dist = self.policy(params, demo["obs"], demo["mask"])
        return bc_loss(dist, demo["action"], demo["active"], demo["key"])

    def bc_update(self, params, bc_opt, key: jax.Array, lr: jax.Array):
        """ml-agents' BC step after an RL update: ``bc_epochs`` x ``bc_minibatches`` Adam steps of the actor alone
        on the BC loss at learning rate ``lr``; ``(params, bc_opt, {"bc_loss": ...})``."""
        cfg = self.config
        bc_opt = set_hyperparam(bc_opt, learning_rate=lr)

        def step(carry, demo):
            actor, opt = carry
            loss, grads = jax.value_and_grad(lambda a: self.bc_loss({**params, "actor": a}, demo))(actor)
            updates, opt = self.bc_tx.update(grads, opt, actor)
            return (optax.apply_updates(actor, updates), opt), loss

        demo = self.demo_batches(key, (cfg.bc_epochs * cfg.bc_minibatches,))
        (actor, bc_opt), loss = jax.lax.scan(step, (params["actor"], bc_opt), demo)
        return {**params, "actor": actor}, bc_opt, {"bc_loss": loss}

    def act(self, params, ts, key: jax.Array, carry: Any = None, first: jax.Array | None = None, *,
            greedy: bool = False) -> tuple[Any, Any]:
        """Actions for the world (Box leaves clipped to their bounds): sampled, or the argmax / mean
        (``greedy``), and the new carry. Recurrent: the actor steps from ``carry["actor"]`` (default
        :meth:`initial_carry`), reset where ``first`` (default all True); the critic's carry is passed on."""
        if self.recurrent:
            if carry is None:
                carry = self.initial_carry(ts.active.shape)
            if first is None:
                first = jnp.ones(ts.active.shape[:-1], bool)
            h_a, dist = self.policy_step(params, carry["actor"], ts.obs, ts.action_mask, first)
            carry = {**carry, "actor": h_a}
        else:
            dist = self.policy(params, ts.obs, ts.action_mask)
        return clip_to_spec(self.spec, mode(dist) if greedy else sample(dist, key)), carry


def make_train(config: PPOConfig, env: Env) -> PPOTrainer:
    """The IPPO/MAPPO learner of ``config.algo`` on ``env``."""
    return PPOTrainer(config, env)

"""COMA: counterfactual multi-agent policy gradients (Foerster et al. 2018), pymarl's design, masked.

``make_train(config, env)`` returns a :class:`COMATrainer`, a learner of the protocol
(:class:`~jaxmarl_lab.learners.protocol.Trainer`), like the PPO and value learners. One update = an
on-policy rollout of ``rollout_len`` steps in ``num_envs`` envs, then ``critic_steps``
full-rollout critic steps and one actor step (separate optimisers, as in pymarl).

* actor: the parameter-shared :class:`Actor`, categorical over the legal actions (the
  action mask enters the logits), optionally mixed with epsilon as pymarl does
  (``(1 - eps) softmax + eps / |legal|``, ``eps`` annealed linearly over ``eps_steps``;
  off by default, pymarl uses 0.5 -> 0.01 over 100k steps). Greedy acting is the argmax.
* critic ``Q_i(s, u^{-i}, .)`` (:class:`QCritic`, one output per action of agent ``i``);
  its input per agent is ``[state | own obs | joint one-hot actions of the other agents |
  one-hot agent id]`` where ``state`` is the world's global state, or the masked mean of
  all agents' observations when it has none; agent ``i``'s own action block and the blocks
  of inactive slots are zero. pymarl's "last joint actions" input is left out (the
  critic is feed-forward over the current step).
* counterfactual baseline ``b_i = sum_a pi_i(a) Q_i(s, u^{-i}, a)`` and advantage
  ``A_i = Q_i(s, u) - b_i``, both stop-gradient, from the online critic before this
  update's critic steps (pymarl uses the values its critic saw before stepping);
  actor loss ``-mean_active(A_i log pi_i(u_i)) - ent_coef * mean_active(entropy)``.
* critic: squared error to TD(lambda) targets (:func:`td_lambda_targets`) built from the
  target critic's value of the taken joint action at the next step, over the rollout;
  the target critic is copied every ``target_update`` updates. Bootstrapping stops at
  terminations and for an agent whose ``active`` turns False (its own target ends
  there); truncated episodes and the end of the rollout bootstrap from the true next
  observation (``info["final"]``) with ``sum_a pi_i(a) Q'_i(s', u'^{-i}, a)``, the other
  agents' actions ``u'`` drawn from the current policy. pymarl trains the critic one time
  step at a time ("seq"); here each critic step uses the whole rollout.
* every loss and statistic is a mean over the active slots only; ``reward_alpha`` mixes
  each agent's reward as ``alpha * own + (1 - alpha) * team mean`` (as in PPO).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs_jax.core import Discrete, Env
from jaxmarl_lab.learners.common import LoopState, TrainerBase, clipped_optimizer, global_state, set_hyperparam
from jaxmarl_lab.learners.losses import coma_actor_loss, taken
from jaxmarl_lab.learners.onpolicy import agent_ends, masked_mean, mix_rewards, td_lambda_targets
from jaxmarl_lab.learners.protocol import LearnerInfo
from jaxmarl_lab.networks.policy import Actor, QCritic

ALGOS = ("coma",)
NEG = -1e9


@dataclass(frozen=True)
class COMAConfig:
    """Hyperparameters of COMA (pymarl-like defaults)."""

    algo: str = "coma"
    num_envs: int = 8
    rollout_len: int = 32
    total_steps: int = 200_000
    gamma: float = 0.99
    td_lambda: float = 0.8
    lr: float = 5e-4  # actor
    critic_lr: float = 5e-4
    optimizer: str = "rmsprop"  # rmsprop (pymarl: alpha 0.99, eps 1e-5) | adam
    max_grad_norm: float = 10.0
    critic_steps: int = 1  # critic gradient steps per update, each on the whole rollout
    target_update: int = 200  # copy the critic into the target critic every N updates
    ent_coef: float = 0.001
    eps_start: float = 0.0  # pymarl: 0.5
    eps_end: float = 0.0  # pymarl: 0.01
    eps_steps: int = 100_000  # env-steps to go from eps_start to eps_end
    hidden: int = 64  # actor
    critic_hidden: int = 128
    torso: str = "auto"  # actor torso: mlp | cnn | auto
    agent_id: bool = True  # actor input; the critic always sees the one-hot id
    reward_alpha: float = 1.0

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        for f in ("num_envs", "rollout_len", "total_steps", "critic_steps", "target_update", "eps_steps", "hidden",
                  "critic_hidden"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        for f in ("gamma", "td_lambda", "reward_alpha", "eps_start", "eps_end"):
            v = getattr(self, f)
            if not 0 <= v <= 1:
                raise ValueError(f"{f} must be in [0, 1], got {v!r}")
        for f in ("lr", "critic_lr", "max_grad_norm"):
            if not getattr(self, f) > 0:
                raise ValueError(f"{f} must be > 0, got {getattr(self, f)!r}")
        if not self.ent_coef >= 0:
            raise ValueError(f"ent_coef must be >= 0, got {self.ent_coef!r}")
        if self.optimizer not in ("rmsprop", "adam"):
            raise ValueError(f"optimizer must be 'rmsprop' or 'adam', got {self.optimizer!r}")
        if self.torso not in ("auto", "mlp", "cnn"):
            raise ValueError(f"torso must be 'mlp', 'cnn' or 'auto', got {self.torso!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@struct.dataclass
class COMAState(LoopState):
    """The loop state (``params`` and ``opt`` of ``{"actor", "critic"}``; no carry) with the target critic."""

    target: Any


# ----------------------------------------------------------------------------- losses


def policy_logp(logits: jax.Array, mask: jax.Array, eps: jax.Array | float = 0.0) -> jax.Array:
    """Log-probabilities ``[..., A]`` of ``(1 - eps) softmax(logits) + eps / |legal|`` over the legal actions.

    ``eps = 0`` is the plain masked softmax; illegal actions get log-probability ``NEG``.
    """
    logp = jax.nn.log_softmax(jnp.where(mask, logits, NEG))
    legal = jnp.maximum(mask.sum(-1, keepdims=True), 1).astype(jnp.float32)
    eps = jnp.asarray(eps, jnp.float32)
    mixed = jnp.logaddexp(jnp.log1p(-eps) + logp, jnp.log(eps) - jnp.log(legal))
    return jnp.where(mask, mixed, NEG)


class COMATrainer(TrainerBase):
    """COMA bound to one world; see the module docstring."""

    info = LearnerInfo(recurrent=False, slot_dependent=True, uses_state=True, action_specs=frozenset({"discrete"}))
    """Feed-forward; the critic's input (others' actions, one-hot ids) is sized by ``n_max``; it reads the state."""

    def __init__(self, config: COMAConfig, env: Env):
        if not isinstance(env.action_spec, Discrete):
            raise ValueError(f"{config.algo} needs discrete actions; this world's action spec is {env.action_spec!r}")
        self.setup(config, env)
        cfg = config
        self.num_actions = env.num_actions
        obs_shape = tuple(env.obs_shape)
        self.actor = Actor(env.num_actions, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id)
        self.obs_dim = int(np.prod(obs_shape))
        self.state_dim = int(np.prod(env.state_shape)) if env.state_shape else self.obs_dim
        # critic input layout: [state | own obs | others' one-hot actions (n * A) | one-hot id (n)]
        self.critic_dim = self.state_dim + self.obs_dim + self.n * self.num_actions + self.n
        self.critic = QCritic(env.num_actions, cfg.critic_hidden)

        def make_tx(lr):  # rmsprop: pymarl's alpha 0.99, eps 1e-5
            return clipped_optimizer(cfg.optimizer, lr, cfg.max_grad_norm, rmsprop_decay=0.99)

        self.tx_actor, self.tx_critic = make_tx(cfg.lr), make_tx(cfg.critic_lr)

    # ----- networks -------------------------------------------------------------------
    def _critic_parts(self, obs, state, active):
        """The critic's observation blocks: ``state [..., S]`` (or the masked mean of the observations)
        and the flat own observations ``[..., n, F]``."""
        flat = self._prep(obs).reshape(*obs.shape[: obs.ndim - len(self.base.obs_shape)], -1)  # [..., n, F]
        return global_state(flat, state, active, self.base), flat

    def critic_input(self, obs, state, action, active):
        """Per-agent critic inputs ``[..., n, critic_dim]``: ``[state | own obs | others' actions | id]``.

        ``obs [..., n, *obs_shape]``, ``state [..., *state_shape]`` or None (then the masked
        mean of the observations), ``action`` int ``[..., n]``, ``active`` bool ``[..., n]``.
        """
        n, a_dim = self.n, self.num_actions
        g, flat = self._critic_parts(obs, state, active)
        lead = flat.shape[:-2]
        g = jnp.broadcast_to(g[..., None, :], (*lead, n, g.shape[-1]))
        joint = jax.nn.one_hot(action, a_dim) * active[..., None].astype(jnp.float32)  # [..., n, A]
        others = (1.0 - jnp.eye(n))[:, :, None] * joint[..., None, :, :]  # [..., n (who), n (whose), A]
        others = others.reshape(*lead, n, n * a_dim)
        ids = jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32), (*lead, n, n))
        return jnp.concatenate([g, flat, others, ids], -1)

    def q_values(self, critic_params, obs, state, action, active):
        """``Q_i(s, u^{-i}, .)`` of every slot, ``[..., n, A]``: the critic on :meth:`critic_input`,
        its first layer computed block by block (the state once per step, the one-hot blocks as
        kernel rows; 2.4x fewer multiply-adds in pursuit) rather than on the concatenation."""
        n, a_dim = self.n, self.num_actions
        kernel, bias = QCritic.first_layer(critic_params)
        k_g, k_o, k_a, k_id = jnp.split(kernel, np.cumsum([self.state_dim, self.obs_dim, n * a_dim]))
        g, flat = self._critic_parts(obs, state, active)
        acted = k_a.reshape(n, a_dim, -1)[jnp.arange(n), action] * active[..., None]  # [..., n (whose), H]
        others = jnp.einsum("ij,...jh->...ih", 1.0 - jnp.eye(n), acted)  # own and inactive blocks add exact zeros
        pre = (g @ k_g)[..., None, :] + flat @ k_o + others + k_id + bias
        return QCritic.head(critic_params, pre)

    def policy(self, params, obs, mask, eps=0.0):
        """Log-probabilities ``[..., n, A]`` of the (epsilon-mixed) policy."""
        return policy_logp(self.actor.apply(params["actor"], self._prep(obs)), mask, eps)

    def epsilon(self, steps):
        cfg = self.config
        frac = jnp.clip(steps / cfg.eps_steps, 0.0, 1.0)
        return jnp.asarray(cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start), jnp.float32)

    # ----- runner protocol --------------------------------------------------------------
    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> COMAState:
        """Runner state of one seed; ``hp`` overrides ``lr``/``critic_lr``/``gamma`` (traced); ``params`` continues."""
        cfg = self.config
        hp, k_a, k_c, key, env_state, ts = self.begin(key, hp, {"lr": cfg.lr, "critic_lr": cfg.critic_lr}, ("gamma",))
        if params is None:
            params = {"actor": self.actor.init(k_a, self._prep(ts.obs[0])),
                      "critic": self.critic.init(k_c, jnp.zeros((self.n, self.critic_dim), jnp.float32))}
        opt = {"actor": set_hyperparam(self.tx_actor.init(params["actor"]), learning_rate=hp["lr"]),
               "critic": set_hyperparam(self.tx_critic.init(params["critic"]), learning_rate=hp["critic_lr"])}
        return self.start_state(COMAState, params=params, target=params["critic"], opt=opt, env_state=env_state,
                                ts=ts, key=key, hp=hp, hidden=None, first=None)

    def _rollout(self, s: COMAState):
        """Roll the behaviour policy out; returns the new state, the trajectory dict, the mean return, episodes."""
        eps = self.epsilon(s.steps)

        def act(ts, key, carry, first):
            logp = self.policy(s.params, ts.obs, ts.action_mask, eps)
            return jax.random.categorical(key, logp).astype(jnp.int32), carry, None

        key, k_roll, k_final = jax.random.split(s.key, 3)
        s, tr, ended = self.collect(s, k_roll, act)
        tr["final_action"] = jax.random.categorical(
            k_final, self.policy(s.params, tr["final"].obs, tr["final"].action_mask, eps)).astype(jnp.int32)
        return s.replace(key=key), tr, ended

    def targets(self, params, target, tr: dict, gamma, eps=0.0) -> jax.Array:
        """TD(lambda) critic targets ``[T, E, n]`` of a rollout from the target critic (behaviour ``eps``)."""
        cfg = self.config
        final, active = tr["final"], tr["active"]
        q_t = self.q_values(target, tr["obs"], tr["state"], tr["action"], active)
        q_taken = taken(q_t, tr["action"])  # [T, E, n]
        # the true next step's value where the rollout has none: expected over own action, others sampled
        q_fin = self.q_values(target, final.obs, final.state, tr["final_action"], final.active)
        pi_fin = jnp.exp(self.policy(params, final.obs, final.action_mask, eps))
        v_fin = (pi_fin * q_fin).sum(-1)
        done = tr["done"][..., None]
        next_value = jnp.where(done, v_fin, jnp.concatenate([q_taken[1:], v_fin[-1:]], 0))
        terminal, cut = agent_ends(active, final.active, tr["terminated"], tr["done"])
        reward = mix_rewards(tr["reward"], active, cfg.reward_alpha)
        return jax.lax.stop_gradient(td_lambda_targets(reward, next_value, terminal, cut, gamma, cfg.td_lambda))

    def critic_loss(self, critic_params, tr: dict, targets) -> jax.Array:
        """Masked mean squared TD(lambda) error of the taken actions."""
        q = self.q_values(critic_params, tr["obs"], tr["state"], tr["action"], tr["active"])
        return masked_mean((taken(q, tr["action"]) - targets) ** 2, tr["active"])

    def update(self, s: COMAState) -> tuple[COMAState, dict]:
        """One update: rollout, TD(lambda) targets, one actor step, ``critic_steps`` critic steps, target copy.

        Metrics: ``loss`` (actor + critic loss), ``actor_loss``, ``critic_loss``, ``policy_loss``,
        ``entropy``, ``advantage`` (mean ``|A|``), ``q`` (mean ``Q(s, u)``), ``epsilon``, ``return``,
        ``episodes``, ``env_steps``.
        """
        cfg = self.config
        eps = self.epsilon(s.steps)
        s, tr, ended = self._rollout(s)
        gamma = s.hp.get("gamma", cfg.gamma)
        targets = self.targets(s.params, s.target, tr, gamma, eps)
        # actor: advantages from the critic as it was before this update's critic steps
        q = jax.lax.stop_gradient(self.q_values(s.params["critic"], tr["obs"], tr["state"], tr["action"],
                                                tr["active"]))

        def a_loss(actor_params):
            logp_all = self.policy({"actor": actor_params}, tr["obs"], tr["mask"], eps)
            return coma_actor_loss(logp_all, q, tr["action"], tr["active"], cfg.ent_coef)

        (a_l, aux), grads = jax.value_and_grad(a_loss, has_aux=True)(s.params["actor"])
        updates, opt_a = self.tx_actor.update(grads, s.opt["actor"], s.params["actor"])
        actor = optax.apply_updates(s.params["actor"], updates)

        def c_step(carry, _):
            params, opt = carry
            loss, grads = jax.value_and_grad(self.critic_loss)(params, tr, targets)
            updates, opt = self.tx_critic.update(grads, opt, params)
            return (optax.apply_updates(params, updates), opt), loss

        if cfg.critic_steps == 1:  # no scan: XLA shares the loss's forward pass with ``q`` above
            (critic, opt_c), c_l = c_step((s.params["critic"], s.opt["critic"]), None)
        else:
            (critic, opt_c), c_l = jax.lax.scan(c_step, (s.params["critic"], s.opt["critic"]), None, cfg.critic_steps)
        copy = (s.update + 1) % cfg.target_update == 0
        target = jax.tree.map(lambda t, p: jnp.where(copy, p, t), s.target, critic)
        s, common = self.advance(s, ended, params={"actor": actor, "critic": critic}, target=target,
                                 opt={"actor": opt_a, "critic": opt_c})
        metrics = {"loss": a_l + c_l.mean(), "actor_loss": a_l, "critic_loss": c_l.mean(), **aux,
                   "q": masked_mean(taken(q, tr["action"]), tr["active"]), "epsilon": eps, **common}
        return s, {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}

    def initial_carry(self, lead: tuple[int, ...]) -> None:
        """None: the actor is feed-forward."""
        return None

    def act(self, params, ts, key: jax.Array, carry: Any = None, first: jax.Array | None = None, *,
            greedy: bool = False) -> tuple[jax.Array, Any]:
        """Actions ``[..., n]``: sampled from the policy (no epsilon), or its most likely ones (``greedy``);
        the carry is passed on (feed-forward)."""
        logp = self.policy(params, ts.obs, ts.action_mask)
        return (jnp.argmax(logp, -1) if greedy else jax.random.categorical(key, logp)).astype(jnp.int32), carry


def make_train(config: COMAConfig, env: Env) -> COMATrainer:
    """The COMA learner on ``env``."""
    return COMATrainer(config, env)

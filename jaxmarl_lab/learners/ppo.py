"""PPO with parameter sharing: IPPO (local critic) and MAPPO (centralised critic).

``make_train(config, env)`` returns a :class:`PPOTrainer` with the runner protocol
(``init``, ``update``, ``train``), so it shares the sweep, host loop, checkpoints and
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
* ``reward_alpha`` mixes each agent's reward as ``alpha * own + (1 - alpha) * team mean``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_jax.core import Discrete, Env, mask_size
from envs_jax.wrappers import AutoReset, EpisodeStats
from jaxmarl_lab.learners import evaluate
from jaxmarl_lab.learners.onpolicy import gae, masked_mean, masked_normalise, mix_rewards
from jaxmarl_lab.networks.policy import (
    NEG,
    Actor,
    Categorical,
    Critic,
    SpecActor,
    clip_to_spec,
    entropy,
    log_prob,
    mask_dists,
    mode,
    sample,
)

ALGOS = ("ippo", "mappo")


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of IPPO/MAPPO (MAPPO-repository-like defaults)."""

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
    agent_id: bool = True
    reward_alpha: float = 1.0
    log_std_init: float = 0.0  # initial log-std of the Gaussian heads (Box actions)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        for f in ("num_envs", "rollout_len", "total_steps", "epochs", "minibatches", "hidden"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        if (self.num_envs * self.rollout_len) % self.minibatches:
            raise ValueError(f"num_envs * rollout_len ({self.num_envs * self.rollout_len}) must be divisible by "
                             f"minibatches ({self.minibatches})")
        for f, lo, hi in (("gamma", 0, 1), ("gae_lambda", 0, 1), ("reward_alpha", 0, 1)):
            if not lo <= getattr(self, f) <= hi:
                raise ValueError(f"{f} must be in [{lo}, {hi}], got {getattr(self, f)}")
        if self.lr <= 0 or self.clip <= 0:
            raise ValueError(f"lr and clip must be > 0, got lr={self.lr}, clip={self.clip}")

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


@struct.dataclass
class PPOState:
    params: Any
    opt: Any
    env_state: Any
    ts: Any
    key: jax.Array
    update: jax.Array
    steps: jax.Array
    last_return: jax.Array
    hp: dict


def masked_logits(logits, mask):
    return jnp.where(mask, logits, NEG)


class PPOTrainer:
    """IPPO/MAPPO bound to one world; see the module docstring."""

    def __init__(self, config: PPOConfig, env: Env):
        self.config = cfg = config
        self.base = env
        self.env = EpisodeStats(AutoReset(env, final=True))
        self.n = env.n_max
        self.steps_per_update = cfg.num_envs * cfg.rollout_len
        self.num_updates = max(1, cfg.total_steps // self.steps_per_update)
        self.update_offset = 0
        obs_shape = tuple(env.obs_shape)
        self.spec = env.action_spec
        if mask_size(self.spec) != env.num_actions:
            raise ValueError(f"{env.name}: num_actions={env.num_actions} does not match its action spec {self.spec!r}")
        self.discrete = isinstance(self.spec, Discrete)
        if self.discrete:
            self.actor = Actor(env.num_actions, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id)
        else:
            self.actor = SpecActor(self.spec, obs_shape, cfg.torso, cfg.hidden, cfg.agent_id, cfg.log_std_init)
        if cfg.algo == "mappo":
            import numpy as np

            s = int(np.prod(env.state_shape)) if env.state_shape else int(np.prod(obs_shape))
            self.critic_shape = (s + int(np.prod(obs_shape)),)
            self.critic = Critic(self.critic_shape, "mlp", cfg.hidden, cfg.agent_id)
        else:
            self.critic_shape = obs_shape
            self.critic = Critic(obs_shape, cfg.torso, cfg.hidden, cfg.agent_id)
        total = self.num_updates * cfg.epochs * cfg.minibatches
        self.total_grad_steps = total

        def make_opt(learning_rate):
            return optax.adam(learning_rate, eps=1e-5)

        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                              optax.inject_hyperparams(make_opt)(learning_rate=cfg.lr))

    # ----- networks -------------------------------------------------------------------
    def _prep(self, obs):
        return obs.astype(jnp.float32) * self.base.obs_scale

    def critic_input(self, obs, state, active):
        """Per-agent critic inputs: the observation (IPPO) or ``[state | own obs]`` (MAPPO)."""
        x = self._prep(obs)
        if self.config.algo == "ippo":
            return x
        flat = x.reshape(*x.shape[: -len(self.base.obs_shape)], -1)  # [..., n, F]
        if state is None:
            w = active[..., None].astype(jnp.float32)
            g = (flat * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)
        else:
            g = state.reshape(*state.shape[: state.ndim - len(self.base.state_shape)], -1).astype(jnp.float32)
        g = jnp.broadcast_to(g[..., None, :], (*flat.shape[:-1], g.shape[-1]))
        return jnp.concatenate([g, flat], -1)

    def policy(self, params, obs, mask):
        """Action distributions of the spec's structure; the mask enters the Discrete leaf."""
        out = self.actor.apply(params["actor"], self._prep(obs))
        if self.discrete:
            return Categorical.from_logits(masked_logits(out, mask))
        return mask_dists(out, mask)

    def value(self, params, obs, state, active):
        return self.critic.apply(params["critic"], self.critic_input(obs, state, active))

    # ----- runner protocol --------------------------------------------------------------
    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> PPOState:
        """Runner state of one seed; ``hp`` overrides ``lr`` (traced); ``params`` continues from given weights."""
        cfg = self.config
        hp = {"lr": jnp.asarray(cfg.lr, jnp.float32),
              **({} if hp is None else {k: jnp.asarray(v, jnp.float32) for k, v in hp.items()})}
        k_a, k_c, k_env, key = jax.random.split(key, 4)
        env_state, ts = jax.vmap(self.env.reset)(jax.random.split(k_env, cfg.num_envs))
        if params is None:
            obs1 = self._prep(ts.obs[0])
            state1 = None if ts.state is None else ts.state[0]
            params = {"actor": self.actor.init(k_a, obs1),
                      "critic": self.critic.init(k_c, self.critic_input(ts.obs[0], state1, ts.active[0]))}
        opt = self.tx.init(params)
        opt[1].hyperparams["learning_rate"] = hp["lr"]
        zero = jnp.zeros((), jnp.int32)
        return PPOState(params=params, opt=opt, env_state=env_state, ts=ts, key=key, update=zero, steps=zero,
                        last_return=jnp.zeros((), jnp.float32), hp=hp)

    def _rollout(self, s: PPOState):
        cfg = self.config

        def step(carry, key):
            env_state, ts = carry
            k_act, k_env = jax.random.split(key)
            dist = self.policy(s.params, ts.obs, ts.action_mask)
            action = sample(dist, k_act)
            logp = log_prob(dist, action)
            value = self.value(s.params, ts.obs, ts.state, ts.active)
            env_state, nxt = jax.vmap(self.env.step)(jax.random.split(k_env, cfg.num_envs), env_state,
                                                     clip_to_spec(self.spec, action))
            final = nxt.info["final"]
            ep = nxt.info["episode"]
            out = dict(obs=ts.obs, state=ts.state, action=action, mask=ts.action_mask, logp=logp, value=value,
                       reward=nxt.reward, active=ts.active, final=final, terminated=nxt.terminated,
                       done=nxt.done, ep_done=ep["done"], ep_ret=ep["mean_return"])
            return (env_state, nxt), out

        key, sub = jax.random.split(s.key)
        (env_state, ts), tr = jax.lax.scan(step, (s.env_state, s.ts), jax.random.split(sub, cfg.rollout_len))
        final = tr["final"]
        next_value = self.value(s.params, final.obs, final.state, final.active)
        active = tr["active"]
        left = active & ~final.active  # the agent's part of the episode ended this step
        terminal = (tr["terminated"][..., None] | left).astype(jnp.float32)
        cut = (tr["done"][..., None] | left).astype(jnp.float32)
        reward = mix_rewards(tr["reward"], active, cfg.reward_alpha)
        adv, ret = gae(reward, tr["value"], next_value, terminal, cut, s.hp.get("gamma", cfg.gamma),
                       cfg.gae_lambda)
        batch = Rollout(obs=tr["obs"], state=tr["state"], action=tr["action"], mask=tr["mask"], logp=tr["logp"],
                        value=tr["value"], reward=reward, active=active, adv=adv, ret=ret)
        n_done = tr["ep_done"].sum()
        mean_ret = jnp.where(n_done > 0, (tr["ep_ret"] * tr["ep_done"]).sum() / jnp.maximum(n_done, 1),
                             s.last_return)
        return s.replace(env_state=env_state, ts=ts, key=key), batch, mean_ret, n_done

    def loss(self, params, mb: Rollout):
        """Clipped PPO loss of a minibatch ``[B, n, ...]`` over its active slots."""
        cfg = self.config
        dist = self.policy(params, mb.obs, mb.mask)
        logp, ent = log_prob(dist, mb.action), entropy(dist)
        act = mb.active
        adv = masked_normalise(mb.adv, act)
        ratio = jnp.exp(logp - mb.logp)
        pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv)
        v = self.value(params, mb.obs, mb.state, act)
        v_loss = (v - mb.ret) ** 2
        if cfg.clip_value:
            v_clip = mb.value + jnp.clip(v - mb.value, -cfg.clip, cfg.clip)
            v_loss = jnp.maximum(v_loss, (v_clip - mb.ret) ** 2)
        pg_l, v_l, ent_l = masked_mean(pg, act), 0.5 * masked_mean(v_loss, act), masked_mean(ent, act)
        total = pg_l + cfg.vf_coef * v_l - cfg.ent_coef * ent_l
        return total, {"policy_loss": pg_l, "value_loss": v_l, "entropy": ent_l}

    def update(self, s: PPOState) -> tuple[PPOState, dict]:
        cfg = self.config
        s, batch, mean_ret, n_done = self._rollout(s)
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), batch)  # [T*E, n, ...]
        size = self.steps_per_update
        if cfg.anneal_lr:
            # update_offset: where this trainer's updates start in a longer run (a curriculum stage)
            frac = jnp.clip(1.0 - (s.update - self.update_offset).astype(jnp.float32) / self.num_updates, 0.0, 1.0)
            s.opt[1].hyperparams["learning_rate"] = s.hp["lr"] * frac

        def epoch(carry, key):
            params, opt = carry
            perm = jax.random.permutation(key, size)
            mbs = jax.tree.map(lambda x: x[perm].reshape(cfg.minibatches, -1, *x.shape[1:]), flat)

            def mb_step(carry, mb):
                params, opt = carry
                (loss, aux), grads = jax.value_and_grad(self.loss, has_aux=True)(params, mb)
                updates, opt = self.tx.update(grads, opt, params)
                return (optax.apply_updates(params, updates), opt), {"loss": loss, **aux}

            return jax.lax.scan(mb_step, (params, opt), mbs)

        key, sub = jax.random.split(s.key)
        (params, opt), info = jax.lax.scan(epoch, (s.params, s.opt), jax.random.split(sub, cfg.epochs))
        steps = s.steps + size
        s = s.replace(params=params, opt=opt, key=key, update=s.update + 1, steps=steps, last_return=mean_ret)
        metrics = {k: v.mean() for k, v in info.items()}
        metrics.update({"return": mean_ret, "episodes": n_done.astype(jnp.float32)})
        return s, metrics

    def train(self, key: jax.Array, hp: dict | None = None) -> tuple[PPOState, dict]:
        """The whole run of one seed as one scan."""
        return jax.lax.scan(lambda s, _: self.update(s), self.init(key, hp), None, self.num_updates)

    def act(self, params, ts, key, greedy: bool = False):
        """Actions for the world (Box leaves clipped to their bounds): sampled, or the argmax / mean."""
        dist = self.policy(params, ts.obs, ts.action_mask)
        return clip_to_spec(self.spec, mode(dist) if greedy else sample(dist, key))

    def greedy_returns(self, params, key: jax.Array, episodes: int, env: Env | None = None) -> jax.Array:
        """Mean per-agent return ``[episodes]`` of episodes with the most likely actions (on ``env`` or the
        training world), see :func:`jaxmarl_lab.learners.evaluate.greedy_returns`."""

        def act(ts, k, carry, first):
            return self.act(params, ts, k, True), carry

        return evaluate.greedy_returns(env if env is not None else self.base, act, key, episodes)


def make_train(config: PPOConfig, env: Env) -> PPOTrainer:
    """The IPPO/MAPPO learner of ``config.algo`` on ``env``."""
    return PPOTrainer(config, env)

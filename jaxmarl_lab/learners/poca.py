"""MA-POCA: multi-agent posthumous credit assignment (Cohen et al. 2021), ml-agents' POCA trainer, masked.

``make_train(config, env)`` returns a :class:`POCATrainer`, PPO's learner (:mod:`jaxmarl_lab.learners.ppo`:
the same parameter-shared actor for any action spec, rollout, minibatches, epochs and clipped surrogate)
with MA-POCA's centralised critic in place of PPO's (:class:`~jaxmarl_lab.networks.poca.POCACritic`):

* the group's reward at a step is the sum of its agents' rewards plus the world's group reward
  ``info[group_reward_key]`` where the world reports one (ml-agents' extrinsic reward with
  ``add_groupmate_rewards`` and the group reward); a world that adds its group reward to every agent's
  reward should be built without doing so (the swarm world's ``group_in_reward=False``);
* the value ``V`` attends over the active agents' observations; the group's lambda-returns ``G`` are computed
  per env from it (:func:`~jaxmarl_lab.learners.onpolicy.gae` with ``gae_lambda``), bootstrapping from ``V`` of
  the true next observations at truncations and rollout ends, not at terminations;
* agent ``i``'s counterfactual baseline ``b_i`` attends over its own observation and the other active agents'
  (observation, action) pairs; its advantage is ``G - b_i``, standardised over the active slots of a
  minibatch;
* posthumous credit: an agent that dies (leaves the agent mask) stops acting and contributes nothing to any
  loss, but the returns of its earlier steps are the group's, which carry the rewards the group earns after
  its death;
* the loss is ml-agents': ``policy + vf_coef (value + baseline_coef baseline) - ent_coef entropy``, the value
  and every active agent's baseline regressing on ``G`` with PPO's clipped squared error
  (:func:`~jaxmarl_lab.learners.losses.poca_loss`), one Adam optimiser over actor and critic.

Differences from ml-agents: advantages are standardised per minibatch (ml-agents: over the update buffer); the
critic's observation encoder is one dense layer on the flattened observation; no LSTM; ``norm_obs``
standardises the actor's and the critic's observations with the same statistics. Not supported: recurrent
networks and ``norm_value``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Env, action_shapes, check_int
from jaxmarl_lab.learners.losses import poca_loss
from jaxmarl_lab.learners.onpolicy import gae
from jaxmarl_lab.learners.ppo import PPOConfig, PPOState, PPOTrainer
from jaxmarl_lab.learners.protocol import LearnerInfo
from jaxmarl_lab.networks.poca import POCACritic, action_features
from jaxmarl_lab.networks.policy import entropy, log_prob, sample

ALGOS = ("poca",)


@dataclass(frozen=True)
class POCAConfig(PPOConfig):
    """Hyperparameters of MA-POCA: PPO's (:class:`~jaxmarl_lab.learners.ppo.PPOConfig`; ``gae_lambda`` is
    the lambda of the returns) and the critic's."""

    algos: ClassVar[tuple[str, ...]] = ALGOS
    algo: str = "poca"
    embed: int = 64  # the critic's entity embedding
    heads: int = 4  # its attention heads
    baseline_coef: float = 0.5  # ml-agents: loss = policy + 0.5 (value + 0.5 baseline) - beta entropy
    group_reward_key: str = "group_reward"  # the world's info entry added to the group's reward ("" for none)

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("embed", "heads"):
            check_int(f, getattr(self, f), 1)
        if self.embed % self.heads:
            raise ValueError(f"embed ({self.embed}) must be divisible by heads ({self.heads})")
        if self.baseline_coef < 0:
            raise ValueError(f"baseline_coef must be >= 0, got {self.baseline_coef}")
        if self.recurrent != "none" or self.norm_value or self.critic_torso:
            raise ValueError("MA-POCA supports neither recurrent='gru', norm_value nor critic_torso "
                             f"(got recurrent={self.recurrent!r}, norm_value={self.norm_value}, "
                             f"critic_torso={self.critic_torso!r})")


@struct.dataclass
class POCARollout:
    """A time-major rollout ``[T, E, ...]``: per agent ``[T, E, n]`` and per group ``[T, E]`` (value, ret)."""

    obs: jax.Array
    action: Any
    mask: jax.Array
    logp: jax.Array
    value: jax.Array  # [T, E] the group's value
    baseline: jax.Array  # [T, E, n]
    active: jax.Array
    adv: jax.Array  # [T, E, n] G - b_i
    ret: jax.Array  # [T, E] the group's lambda-returns G
    state: Any = None


class POCATrainer(PPOTrainer):
    """MA-POCA bound to one world; see the module docstring."""

    def __init__(self, config: POCAConfig, env: Env):
        super().__init__(config, env)
        self.critic = POCACritic(config.hidden, config.embed, config.heads)
        self.flat_critic = False

    @property
    def info(self) -> LearnerInfo:
        """Feed-forward; tied to ``n_max`` only by the actor's agent ids (the critic attends over any number of
        slots); reads observations, not the global state."""
        return LearnerInfo(recurrent=False, slot_dependent=self.config.agent_id, uses_state=False,
                           action_specs=frozenset({"discrete", "box", "mixed"}))

    def _critic_obs(self, params: Any, obs: jax.Array) -> jax.Array:
        x = self.actor_input(params, obs)
        return x.reshape(*x.shape[: x.ndim - len(self.base.obs_shape)], -1)

    def critic_values(self, params: Any, obs: jax.Array, action: Any, active: jax.Array
                      ) -> tuple[jax.Array, jax.Array]:
        """``(V [...], b [..., n])`` of observations ``[..., n, ...]`` and actions of the spec."""
        return self.critic.apply(params["critic"], self._critic_obs(params, obs),
                                 action_features(self.spec, action), active)

    def group_value(self, params: Any, obs: jax.Array, active: jax.Array) -> jax.Array:
        """The group's value ``[...]`` over the active agents' observations ``[..., n, ...]``."""
        return self.critic.apply(params["critic"], self._critic_obs(params, obs), active, method=POCACritic.value)

    def init_critic(self, key: jax.Array, ts: Any) -> Any:
        """The critic's parameters, built on one env's time step ``ts`` (no-op actions)."""
        action = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), action_shapes(self.spec, self.n))
        obs = self._prep(ts.obs).reshape(self.n, -1)
        return self.critic.init(key, obs, action_features(self.spec, action), ts.active)

    def value(self, params: Any, obs: jax.Array, state: Any, active: jax.Array) -> jax.Array:
        """Every agent's value ``[..., n]``: the group's."""
        return jnp.broadcast_to(self.group_value(params, obs, active)[..., None], active.shape)

    def _group_reward(self, ts: Any, nxt: Any) -> jax.Array:
        r = (nxt.reward * ts.active).sum(-1)
        key = self.config.group_reward_key
        return r + nxt.info[key] if key and key in nxt.info else r

    def _rollout(self, s: PPOState):
        """Sampled actions of the behaviour policy, then the group's values and lambda-returns and the agents'
        baselines and advantages; ``(state, POCARollout [T, E, ...], ended episodes)``."""
        cfg = self.config

        def act(ts, key, hidden, first):
            dist = self.policy(s.params, ts.obs, ts.action_mask)
            action = sample(dist, key)
            return action, hidden, {"logp": log_prob(dist, action)}

        def keep(ts, action, aux, nxt, hidden, first):
            return {**self.record(ts, action, nxt), **aux, "group": self._group_reward(ts, nxt)}

        key, sub = jax.random.split(s.key)
        s, tr, ended = self.collect(s, sub, act, keep)
        final, active = tr["final"], tr["active"]
        value, baseline = self.critic_values(s.params, tr["obs"], tr["action"], active)
        next_value = self.group_value(s.params, final.obs, final.active)
        _, ret = gae(tr["group"], value, next_value, tr["terminated"].astype(jnp.float32),
                     tr["done"].astype(jnp.float32), s.hp.get("gamma", cfg.gamma), cfg.gae_lambda)
        adv = (ret[..., None] - baseline) * active
        batch = POCARollout(obs=tr["obs"], action=tr["action"], mask=tr["mask"], logp=tr["logp"], value=value,
                            baseline=baseline, active=active, adv=adv, ret=ret)
        return s.replace(key=key), batch, ended

    def loss(self, params: Any, mb: POCARollout) -> tuple[jax.Array, dict]:
        """MA-POCA's loss of a minibatch ``[B, n, ...]`` (:func:`~jaxmarl_lab.learners.losses.poca_loss`)."""
        cfg = self.config
        dist = self.policy(params, mb.obs, mb.mask)
        value, baseline = self.critic_values(params, mb.obs, mb.action, mb.active)
        return poca_loss(log_prob(dist, mb.action), entropy(dist), value, baseline, mb.logp, mb.value, mb.baseline,
                         mb.adv, mb.ret, mb.active, clip=cfg.clip, clip_value=cfg.clip_value, vf_coef=cfg.vf_coef,
                         baseline_coef=cfg.baseline_coef, ent_coef=cfg.ent_coef)


def make_train(config: POCAConfig, env: Env) -> POCATrainer:
    """The MA-POCA learner on ``env``."""
    return POCATrainer(config, env)

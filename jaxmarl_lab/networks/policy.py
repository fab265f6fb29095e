"""Actor and critic networks of the policy-gradient learners (parameter-shared over agents).

:class:`Actor` gives categorical logits for discrete worlds. :class:`SpecActor` serves any
action spec (``envs_jax.core``): one head per leaf, a masked :class:`Categorical` for a
``Discrete`` leaf and a :class:`DiagGaussian` with a state-independent log-std for a ``Box``
leaf; a mixed spec's log-probability and entropy are sums over its leaves
(:func:`log_prob`, :func:`entropy`). Gaussian samples are unbounded; the log-probability
is that of the unclipped sample and :func:`clip_to_spec` clips it to the bounds only on its
way to the world (the usual PPO choice, no tanh squashing).

:class:`RecurrentActor` and :class:`RecurrentCritic` are their GRU versions (recurrent PPO):
torso -> agent id -> GRU cell -> heads over a time-major sequence per call (one step to act, a
whole rollout in the loss: the torso and heads batched over the steps, only the cell in a scan),
the carry reset where an episode starts.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import ActionSpec, Box, Discrete
from jaxmarl_lab.networks.init import orthogonal
from jaxmarl_lab.networks.torsos import make_torso, one_hot_ids

Array = jax.Array
NEG = -1e9  # the logit of an illegal action


def _ortho(scale: float):
    return orthogonal(scale)


def _features(module: nn.Module, x: Array, shape: tuple[int, ...], dense: bool = True) -> Array:
    """``module``'s torso features of ``x [..., n, *shape]``, with a one-hot agent id joined when
    ``module.agent_id`` (then a tanh dense layer, ``dense``). Call inside ``module``'s compact method."""
    h = make_torso(module.torso, module.hidden, shape)(x)
    if module.agent_id:
        h = jnp.concatenate([h, one_hot_ids(h.shape[-2], h.shape[:-2])], -1)
        if dense:
            h = nn.tanh(nn.Dense(module.hidden, kernel_init=_ortho(np.sqrt(2)))(h))
    return h


class Actor(nn.Module):
    """Per-agent policy logits ``[..., n, A]`` from observations ``[..., n, *obs_shape]``."""

    num_actions: int
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, obs):
        h = _features(self, obs, self.obs_shape)
        return nn.Dense(self.num_actions, kernel_init=_ortho(0.01))(h)


class Critic(nn.Module):
    """Per-agent values ``[..., n]`` from per-agent inputs ``[..., n, *in_shape]`` (obs, or state + obs)."""

    in_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, x):
        h = _features(self, x, self.in_shape)
        return nn.Dense(1, kernel_init=_ortho(1.0))(h)[..., 0]


class QCritic(nn.Module):
    """Per-agent action values ``[..., n, A]`` from flat per-agent inputs ``[..., n, D]`` (COMA's critic).

    A ReLU MLP of ``layers`` x ``hidden`` units, then one output per action of the agent.
    :meth:`first_layer` and :meth:`head` split its parameters at the first layer's
    pre-activation, for a caller whose inputs are made of blocks (shared by all agents,
    one-hot) to compute that layer block by block instead of on the concatenated input.
    """

    num_actions: int
    hidden: int = 128
    layers: int = 2

    @nn.compact
    def __call__(self, x):
        h = x.astype(jnp.float32)
        for _ in range(self.layers):
            h = nn.relu(nn.Dense(self.hidden)(h))
        return nn.Dense(self.num_actions)(h)

    @staticmethod
    def first_layer(params: Mapping) -> tuple[Array, Array]:
        """The first layer's ``(kernel [D, hidden], bias [hidden])`` in ``params`` (from ``init``)."""
        p = params["params"]["Dense_0"]
        return p["kernel"], p["bias"]

    @staticmethod
    def head(params: Mapping, pre: Array) -> Array:
        """Action values from the first layer's pre-activation ``pre [..., hidden]``."""
        p = params["params"]
        h = pre
        for i in range(1, len(p)):
            h = jax.nn.relu(h) @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"]
        return h


# ----------------------------------------------------------------------------- action heads for any action spec
@struct.dataclass
class Categorical:
    """A categorical distribution over the last axis; ``logits`` already carry the action mask."""

    logits: Array  # [..., A]
    logp: Array  # [..., A] log-probabilities (log-softmax of the logits)

    @classmethod
    def from_logits(cls, logits: Array) -> Categorical:
        return cls(logits=logits, logp=jax.nn.log_softmax(logits))

    def sample(self, key: Array) -> Array:
        return jax.random.categorical(key, self.logits).astype(jnp.int32)

    def log_prob(self, action: Array) -> Array:
        return jnp.take_along_axis(self.logp, action[..., None], -1)[..., 0]

    def entropy(self) -> Array:
        return -(jnp.exp(self.logp) * self.logp).sum(-1)

    def mode(self) -> Array:
        return jnp.argmax(self.logits, -1).astype(jnp.int32)


@struct.dataclass
class DiagGaussian:
    """A diagonal Gaussian over the trailing ``len(log_std.shape)`` axes (one event per agent)."""

    mean: Array  # [..., *shape]
    log_std: Array  # [*shape], shared by every input (state-independent)

    def _event_axes(self) -> tuple[int, ...]:
        return tuple(range(-self.log_std.ndim, 0))

    def sample(self, key: Array) -> Array:
        return self.mean + jnp.exp(self.log_std) * jax.random.normal(key, self.mean.shape, self.mean.dtype)

    def log_prob(self, x: Array) -> Array:
        z = (x - self.mean) * jnp.exp(-self.log_std)
        return (-0.5 * z**2 - self.log_std - 0.5 * LOG_2PI).sum(self._event_axes())

    def entropy(self) -> Array:
        per_dim = jnp.broadcast_to(self.log_std + 0.5 * (1.0 + LOG_2PI), self.mean.shape)
        return per_dim.sum(self._event_axes())

    def mode(self) -> Array:
        return self.mean


LOG_2PI = float(np.log(2 * np.pi))
Distribution = Categorical | DiagGaussian


def is_dist(x: Any) -> bool:
    return isinstance(x, Categorical | DiagGaussian)


def _leaves(dists: Any) -> list[Distribution]:
    return jax.tree.leaves(dists, is_leaf=is_dist)


def _sum(parts: list[Array]) -> Array:
    total = parts[0]
    for p in parts[1:]:
        total = total + p
    return total


def sample(dists: Any, key: Array) -> Any:
    """One draw per distribution of a spec-shaped tree (a single leaf uses ``key`` itself)."""
    leaves, tree = jax.tree.flatten(dists, is_leaf=is_dist)
    keys = [key] if len(leaves) == 1 else list(jax.random.split(key, len(leaves)))
    return jax.tree.unflatten(tree, [d.sample(k) for d, k in zip(leaves, keys, strict=True)])


def log_prob(dists: Any, actions: Any) -> Array:
    """Joint log-probability per agent: the sum over the leaves."""
    return _sum([d.log_prob(a) for d, a in zip(_leaves(dists), jax.tree.leaves(actions), strict=True)])


def entropy(dists: Any) -> Array:
    """Joint entropy per agent: the sum over the leaves (they are independent given the observation)."""
    return _sum([d.entropy() for d in _leaves(dists)])


def mode(dists: Any) -> Any:
    """The most likely action of every leaf: argmax / mean."""
    return jax.tree.map(lambda d: d.mode(), dists, is_leaf=is_dist)


def mask_dists(dists: Any, mask: Array) -> Any:
    """Put the action mask ``[..., A]`` into the (one) Categorical leaf; Gaussian leaves are unmasked."""
    return jax.tree.map(lambda d: Categorical.from_logits(jnp.where(mask, d.logits, NEG))
                        if isinstance(d, Categorical) else d, dists, is_leaf=is_dist)


def clip_to_spec(spec: ActionSpec, actions: Any) -> Any:
    """Actions as sent to the world: Box leaves clipped to their bounds, discrete ones unchanged."""
    return jax.tree.map(lambda s, a: jnp.clip(a, s.low, s.high) if isinstance(s, Box) else a, spec, actions)


class CategoricalHead(nn.Module):
    """Logits of ``n`` actions from features ``[..., H]`` (unmasked; see :func:`mask_dists`)."""

    n: int

    @nn.compact
    def __call__(self, h) -> Categorical:
        return Categorical.from_logits(nn.Dense(self.n, kernel_init=_ortho(0.01))(h))


class GaussianHead(nn.Module):
    """A diagonal Gaussian over ``shape``: the mean from features ``[..., H]``, a learned
    state-independent ``log_std`` (initially ``log_std_init``)."""

    shape: tuple[int, ...]
    log_std_init: float = 0.0

    @nn.compact
    def __call__(self, h) -> DiagGaussian:
        mean = nn.Dense(int(np.prod(self.shape)), kernel_init=_ortho(0.01))(h).reshape(*h.shape[:-1], *self.shape)
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), self.shape)
        return DiagGaussian(mean=mean, log_std=log_std)


class SpecActor(nn.Module):
    """Per-agent action distributions for an action spec, from observations ``[..., n, *obs_shape]``.

    The torso (and agent-id layer) of :class:`Actor`, then one head per leaf of ``spec``:
    :class:`CategoricalHead` for ``Discrete``, :class:`GaussianHead` for ``Box``. Returns a
    tree of the spec's structure with a :class:`Categorical` or :class:`DiagGaussian` per leaf.
    """

    spec: Any  # an envs_jax action spec: Discrete, Box or a dict of them
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True
    log_std_init: float = 0.0

    @nn.compact
    def __call__(self, obs):
        h = _features(self, obs, self.obs_shape)
        return _spec_heads(self.spec, h, self.log_std_init)


def _spec_heads(spec: Any, h: Array, log_std_init: float) -> Any:
    """One head per leaf of ``spec`` on features ``h`` (call inside a compact method: the heads
    become submodules of the caller, named ``"head"`` or by the spec's keys)."""

    def head(leaf, name):
        if isinstance(leaf, Discrete):
            return CategoricalHead(leaf.n, name=name)(h)
        return GaussianHead(leaf.shape, log_std_init, name=name)(h)

    if isinstance(spec, Mapping):
        return {k: head(spec[k], k) for k in sorted(spec)}
    return head(spec, "head")


# ----------------------------------------------------------------------------- recurrent actor and critic
class _ResetGRU(nn.Module):
    """One GRU step whose carry is reset to zeros first where ``first`` holds (broadcast over agents)."""

    hidden: int

    @nn.compact
    def __call__(self, carry, inp):
        h, first = inp
        carry = jnp.where(jnp.asarray(first)[..., None, None], 0.0, carry)
        return nn.GRUCell(self.hidden, recurrent_kernel_init=orthogonal(), name="cell")(carry, h)


class _GRUTorso(nn.Module):
    """torso -> (one-hot agent id) -> GRU over a time-major sequence.

    ``(carry [..., n, hidden], x [T, ..., n, *in_shape], first [T, ...]) -> (carry, features [T, ..., n,
    hidden])``: the torso runs batched over all ``T`` steps, only the cell in a scan; the carry of the
    slots whose input is the first of an episode is reset to zeros before that step. The GRU's
    recurrent kernel uses the LAPACK-free orthogonal initialiser.
    """

    in_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    @nn.compact
    def __call__(self, carry, x, first):
        h = _features(self, x, self.in_shape, dense=False)
        scan = nn.scan(_ResetGRU, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0)
        return scan(self.hidden, name="gru")(carry, (h, first))


def zero_carry(hidden: int, lead: tuple[int, ...]) -> Array:
    """The zero GRU carry ``[*lead, hidden]`` (``lead = (*batch, n)``)."""
    return jnp.zeros((*lead, hidden), jnp.float32)


class RecurrentActor(nn.Module):
    """A GRU policy for any action spec: :class:`_GRUTorso`, then :class:`SpecActor`'s heads.

    ``__call__(carry, obs [T, ..., n, *obs_shape], first [T, ...]) -> (carry, dists [T, ...])`` over a
    time-major sequence (``T = 1`` to act; :func:`first_step` drops that axis); the Categorical leaf
    is unmasked (see :func:`mask_dists`).
    """

    spec: Any
    obs_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True
    log_std_init: float = 0.0

    def initial_carry(self, lead: tuple[int, ...]) -> Array:
        return zero_carry(self.hidden, lead)

    @nn.compact
    def __call__(self, carry, obs, first):
        carry, h = _GRUTorso(self.obs_shape, self.torso, self.hidden, self.agent_id, name="core")(carry, obs, first)
        return carry, _spec_heads(self.spec, h, self.log_std_init)


class RecurrentCritic(nn.Module):
    """A GRU critic: ``(carry, x [T, ..., n, *in_shape], first [T, ...]) -> (carry, values [T, ..., n])``."""

    in_shape: tuple[int, ...]
    torso: str = "auto"
    hidden: int = 64
    agent_id: bool = True

    def initial_carry(self, lead: tuple[int, ...]) -> Array:
        return zero_carry(self.hidden, lead)

    @nn.compact
    def __call__(self, carry, x, first):
        carry, h = _GRUTorso(self.in_shape, self.torso, self.hidden, self.agent_id, name="core")(carry, x, first)
        return carry, nn.Dense(1, kernel_init=_ortho(1.0))(h)[..., 0]


def first_step(dists: Any) -> Any:
    """Distributions of a length-1 sequence ``[1, ...]`` as those of its one step (the leading axis
    dropped; a Gaussian's state-independent ``log_std`` has none)."""

    def one(d):
        if isinstance(d, Categorical):
            return Categorical(logits=d.logits[0], logp=d.logp[0])
        return d.replace(mean=d.mean[0])

    return jax.tree.map(one, dists, is_leaf=is_dist)

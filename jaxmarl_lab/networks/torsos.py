"""Feature extractors: an MLP for vectors and a small CNN for egocentric grid views."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLP(nn.Module):
    """ReLU MLP over the flattened trailing ``obs_ndim`` axes."""

    hidden: Sequence[int] = (64, 64)
    obs_ndim: int = 1
    kernel_init: Callable | None = None  # None: flax's default (lecun_normal)

    @nn.compact
    def __call__(self, x):
        x = x.reshape(*x.shape[: x.ndim - self.obs_ndim], -1)
        kw = {} if self.kernel_init is None else {"kernel_init": self.kernel_init}
        for h in self.hidden:
            x = nn.relu(nn.Dense(h, **kw)(x))
        return x


class Conv3x3(nn.Module):
    """A 3x3 'SAME' convolution written as im2col + one matmul.

    Mathematically ``nn.Conv(features, (3, 3), padding="SAME")``; written by hand because
    XLA on CPU runs convolutions inside loops (every training scan) far slower than the
    equivalent matmul (measured ~25x on the pursuit CNN), while matmuls stay fast.
    """

    features: int

    @nn.compact
    def __call__(self, x):
        h, w = x.shape[-3], x.shape[-2]
        p = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(1, 1), (1, 1), (0, 0)])
        cols = jnp.concatenate([p[..., i: i + h, j: j + w, :] for i in range(3) for j in range(3)], -1)
        return nn.Dense(self.features)(cols)


class CNN(nn.Module):
    """3x3 conv stack over ``[..., H, W, C]`` views, then a ReLU dense layer."""

    channels: Sequence[int] = (16, 32)
    hidden: int = 64

    @nn.compact
    def __call__(self, x):
        lead = x.shape[:-3]
        for c in self.channels:
            x = nn.relu(Conv3x3(c)(x))
        x = x.reshape(*lead, -1)
        return nn.relu(nn.Dense(self.hidden)(x))


def torso_kind(kind: str, obs_shape: tuple[int, ...]) -> str:
    """``kind`` with ``"auto"`` resolved by the observations' rank (``"cnn"`` for ``[H, W, C]``)."""
    return ("cnn" if len(obs_shape) == 3 else "mlp") if kind == "auto" else kind


def make_torso(kind: str, hidden: int, obs_shape: tuple[int, ...], mlp_layers: int = 2,
               kernel_init: Callable | None = None) -> nn.Module:
    """``"mlp"`` (any observation; ``mlp_layers`` dense layers of ``hidden`` units, ``kernel_init`` for
    their kernels, None: flax's) or ``"cnn"`` (``[H, W, C]`` views); ``"auto"`` picks by rank."""
    kind = torso_kind(kind, obs_shape)
    if kind == "mlp":
        return MLP(hidden=(hidden,) * mlp_layers, obs_ndim=len(obs_shape), kernel_init=kernel_init)
    if kind == "cnn":
        if len(obs_shape) != 3:
            raise ValueError(f"torso='cnn' needs [H, W, C] observations, got shape {obs_shape}")
        return CNN(hidden=hidden)
    raise ValueError(f"torso must be 'mlp', 'cnn' or 'auto', got {kind!r}")


def one_hot_ids(n: int, lead: tuple[int, ...] = ()) -> jnp.ndarray:
    """One-hot agent ids ``[*lead, n, n]``."""
    return jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32), (*lead, n, n))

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


class PatchConv(nn.Module):
    """A ``kernel x kernel`` convolution of stride ``stride`` with 'SAME' padding, written as im2col + one matmul.

    Mathematically ``nn.Conv(features, (kernel, kernel), strides=stride, padding="SAME")``; written by hand
    because XLA on CPU runs convolutions inside loops (every training scan) far slower than the equivalent
    matmul (measured ~25x on the pursuit CNN), while matmuls stay fast.
    """

    features: int
    kernel: int = 3
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        k, s = self.kernel, self.stride
        h, w = x.shape[-3], x.shape[-2]
        oh, ow = -(-h // s), -(-w // s)
        ph, pw = max((oh - 1) * s + k - h, 0), max((ow - 1) * s + k - w, 0)
        p = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)])
        cols = jnp.concatenate([p[..., i: i + (oh - 1) * s + 1: s, j: j + (ow - 1) * s + 1: s, :]
                                for i in range(k) for j in range(k)], -1)
        return nn.Dense(self.features)(cols)


class Conv3x3(PatchConv):
    """The default torso's 3x3 stride-1 :class:`PatchConv` (its own name keeps saved parameters loadable)."""

    kernel: int = 3
    stride: int = 1


class CNN(nn.Module):
    """A conv stack over ``[..., H, W, C]`` views, then a ReLU dense layer: 3x3 convs of ``channels`` features,
    or ``layers`` ``(features, kernel, stride)`` (:func:`conv_layers`)."""

    channels: Sequence[int] = (16, 32)
    hidden: int = 64
    layers: tuple[tuple[int, int, int], ...] | None = None

    @nn.compact
    def __call__(self, x):
        lead = x.shape[:-3]
        convs = ([Conv3x3(c) for c in self.channels] if self.layers is None
                 else [PatchConv(f, k, s) for f, k, s in self.layers])
        for conv in convs:
            x = nn.relu(conv(x))
        x = x.reshape(*lead, -1)
        return nn.relu(nn.Dense(self.hidden)(x))


def conv_layers(spec: str) -> tuple[tuple[int, int, int], ...]:
    """The layers of a torso spec ``"cnn:16x2s2,32x2,32x2"``: ``(features, kernel, stride)`` per comma-separated
    ``FxK`` or ``FxKsS`` (stride 1 by default)."""
    body = spec.partition(":")[2]
    out = []
    for part in body.split(","):
        f, _, rest = part.strip().partition("x")
        k, sep, st = rest.partition("s")
        if not (f.isdigit() and k.isdigit() and (st.isdigit() or not sep)) or min(int(f), int(k), int(st or 1)) < 1:
            raise ValueError(f"torso {spec!r}: each conv layer is FxK or FxKsS (features, kernel, stride; positive "
                             f"integers), got {part!r}")
        out.append((int(f), int(k), int(st or 1)))
    return tuple(out)


def mlp_widths(spec: str) -> tuple[int, ...]:
    """The layer widths of a torso spec ``"mlp:64,512,512,64"`` (comma-separated positive integers)."""
    parts = [p.strip() for p in spec.partition(":")[2].split(",")]
    if not all(p.isdigit() and int(p) > 0 for p in parts):
        raise ValueError(f"torso {spec!r}: an MLP spec is mlp:W1,W2,... with positive integer widths")
    return tuple(int(p) for p in parts)


def torso_kind(kind: str, obs_shape: tuple[int, ...]) -> str:
    """``kind`` with ``"auto"`` resolved by the observations' rank (``"cnn"`` for ``[H, W, C]``) and a layer spec
    (``"cnn:..."``, ``"mlp:..."``) read as its kind."""
    if kind == "auto":
        return "cnn" if len(obs_shape) == 3 else "mlp"
    return kind.partition(":")[0] if kind.startswith(("cnn:", "mlp:")) else kind


def make_torso(kind: str, hidden: int, obs_shape: tuple[int, ...], mlp_layers: int = 2,
               kernel_init: Callable | None = None) -> nn.Module:
    """``"mlp"`` (any observation; ``mlp_layers`` dense layers of ``hidden`` units, ``kernel_init`` for
    their kernels, None: flax's), ``"mlp:<widths>"`` (dense layers of those widths, e.g. ``"mlp:64,512,512,64"``),
    ``"cnn"`` (``[H, W, C]`` views: two 3x3 convs) or ``"cnn:<layers>"`` (the convs
    of :func:`conv_layers`, e.g. the hole paper's ``"cnn:16x2s2,32x2,32x2"``), each then a dense layer of
    ``hidden``; ``"auto"`` picks by rank."""
    base = torso_kind(kind, obs_shape)
    if base == "mlp":
        widths = mlp_widths(kind) if kind.startswith("mlp:") else (hidden,) * mlp_layers
        return MLP(hidden=widths, obs_ndim=len(obs_shape), kernel_init=kernel_init)
    if base == "cnn":
        if len(obs_shape) != 3:
            raise ValueError(f"torso={kind!r} needs [H, W, C] observations, got shape {obs_shape}")
        return CNN(hidden=hidden, layers=conv_layers(kind) if kind.startswith("cnn:") else None)
    raise ValueError(f"torso must be 'mlp', 'mlp:<widths>', 'cnn', 'cnn:<layers>' or 'auto', got {kind!r}")


def one_hot_ids(n: int, lead: tuple[int, ...] = ()) -> jnp.ndarray:
    """One-hot agent ids ``[*lead, n, n]``."""
    return jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32), (*lead, n, n))

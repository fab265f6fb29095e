"""Value mixers: VDN's sum and QMIX's monotonic hypernetwork mixer, both masked."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from jaxmarl_lab.networks.init import orthogonal


def vdn_mix(qs, active):
    """``Q_tot = sum of the active agents' Qs``; ``qs, active: [..., n]``."""
    return (qs * active).sum(-1)


class QMixer(nn.Module):
    """pymarl's QMIX mixer: hypernetworks of the state give ``|W1|, b1, |W2|, V``.

    ``Q_tot = |w2| . elu(q @ |W1| + b1) + V(s)``; inactive agents' Qs are zeroed so
    they contribute nothing. ``state`` is the world's global state or, for worlds
    without one, a summary of the agents' observations built by the learner. ``init_scale``:
    orthogonal kernels of that scale (JaxMARL's ``MIXER_INIT_SCALE``); None: flax's default.
    """

    embed: int = 32
    hyper_embed: int = 64
    init_scale: float | None = None

    @nn.compact
    def __call__(self, qs, state, active):
        n = qs.shape[-1]
        qs = qs * active
        kw = {} if self.init_scale is None else {"kernel_init": orthogonal(self.init_scale)}
        dense = lambda f: nn.Dense(f, **kw)  # noqa: E731
        w1 = jnp.abs(dense(n * self.embed)(nn.relu(dense(self.hyper_embed)(state))))
        w1 = w1.reshape(*w1.shape[:-1], n, self.embed)
        b1 = dense(self.embed)(state)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", qs, w1) + b1)
        w2 = jnp.abs(dense(self.embed)(nn.relu(dense(self.hyper_embed)(state))))
        v = dense(1)(nn.relu(dense(self.embed)(state)))[..., 0]
        return (hidden * w2).sum(-1) + v

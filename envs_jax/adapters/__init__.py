"""Bridges from other multi-agent libraries into the :mod:`envs_jax.core` protocol.

Each adapter imports its library lazily, so ``envs_jax`` itself never needs them:

* :class:`JaxMARLEnv` wraps a JaxMARL ``MultiAgentEnv`` (``pip install -e ".[bench]"``).
"""

from envs_jax.adapters.jaxmarl import JaxMARLEnv

__all__ = ["JaxMARLEnv"]

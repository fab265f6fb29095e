"""Bridges from other multi-agent libraries into the :mod:`envs_jax.core` protocol.

Each adapter imports its library lazily, so ``envs_jax`` itself never needs them:

* :class:`JaxMARLEnv` wraps a JaxMARL ``MultiAgentEnv`` (``pip install -e ".[bench]"``);
* ``envs_jax.adapters.pettingzoo.parallel_env(name, **overrides)`` goes the other way: any registered world
  as a PettingZoo ``ParallelEnv`` (``pip install -e ".[pettingzoo]"``; import that module to use it);
* ``envs_jax.adapters.brax.brax_env(name, **overrides)``: a world's team as one ``brax.envs.Env``, for brax's
  training agents (``pip install -e ".[brax]"``; import that module to use it).
"""

from envs_jax.adapters.jaxmarl import JaxMARLEnv

__all__ = ["JaxMARLEnv"]

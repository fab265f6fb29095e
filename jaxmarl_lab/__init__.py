"""jaxmarl_lab: jitted multi-agent learners over the worlds of :mod:`envs_jax`."""

__version__ = "0.1.0"

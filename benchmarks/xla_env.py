"""XLA threading of the benchmarks, set on import (XLA reads it when JAX starts its backend).

Ours run on two host devices (one per core; seeds are sharded over them) with one XLA thread
each: the small per-step operations of RL training run faster without Eigen's thread pool
(measured 5-9% per update on the pursuit learners). JaxMARL's scripts run in subprocesses
with :func:`peer_env`: the same environment less that flag, i.e. the threading a user of
those scripts gets.
"""

from __future__ import annotations

import os

ONE_THREAD = "--xla_cpu_multi_thread_eigen=false"


def use_one_thread_per_device() -> None:
    """Two host devices unless ``XLA_FLAGS`` says otherwise, one XLA thread each unless it says otherwise."""
    flags = os.environ.get("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    if "--xla_cpu_multi_thread_eigen" not in flags:
        flags = f"{flags} {ONE_THREAD}"
    os.environ["XLA_FLAGS"] = flags


def peer_env(**extra: str) -> dict:
    """The environment of a JaxMARL subprocess: ours without the one-thread flag, plus ``extra``."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f != ONE_THREAD)
    return {**os.environ, "XLA_FLAGS": flags, **extra}


use_one_thread_per_device()

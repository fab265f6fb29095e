"""jaxmarl_lab: jitted multi-agent learners over the worlds of :mod:`envs_jax`.

Importing the package turns off XLA:CPU's multi-threaded Eigen pool (unless ``XLA_FLAGS``
already sets ``--xla_cpu_multi_thread_eigen``): with it on, two batched LAPACK custom calls
(the QR of flax's orthogonal initialisers, under ``vmap`` over seeds) can run at once on a
2-worker pool, each wait for sub-tasks that need a free worker, and wedge the process for
good (every thread parked on a futex; seen here and in CI, jax 0.10.2). Parallelism comes
from the host devices instead (seeds sharded over ``--xla_force_host_platform_device_count``).
"""

import os
import warnings

__version__ = "0.1.0"

_FLAG = "--xla_cpu_multi_thread_eigen"


def _single_thread_eigen() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG in flags:
        return
    try:
        from jax._src import xla_bridge

        started = bool(xla_bridge._backends)
    except (ImportError, AttributeError):  # pragma: no cover - private API moved
        started = False
    if started:
        warnings.warn(f"jax's backend started before jaxmarl_lab was imported, so {_FLAG}=false could not be set; "
                      "XLA:CPU may deadlock in batched LAPACK calls (see jaxmarl_lab's docstring)", stacklevel=2)
        return
    os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}=false".strip()


_single_thread_eigen()

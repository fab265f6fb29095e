"""``python -m jaxmarl_lab``: see :mod:`jaxmarl_lab.cli`."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

from jaxmarl_lab.cli import main  # noqa: E402

main()

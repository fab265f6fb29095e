"""``python -m jaxmarl_lab``: ``train``/``eval`` (see jaxmarl_lab.cli), ``exp`` (jaxmarl_lab.experiment.cli),
``results`` (jaxmarl_lab.results, without importing jax) and ``docs`` (jaxmarl_lab.docs: write docs/)."""

import sys

if sys.argv[1:2] == ["exp"]:
    from jaxmarl_lab.experiment.cli import main, setup_xla

    setup_xla()
    main(sys.argv[2:])
elif sys.argv[1:2] == ["results"]:
    from jaxmarl_lab.results import main

    main(sys.argv[2:])
elif sys.argv[1:2] == ["docs"]:
    from jaxmarl_lab.docs import main

    sys.exit(main(sys.argv[2:]))
else:
    import os

    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    from jaxmarl_lab.cli import main

    main()

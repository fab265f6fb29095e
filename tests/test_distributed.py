"""The multi-host recipe (:mod:`jaxmarl_lab.distributed`) rehearsed on one machine: two ``jax.distributed``
processes on the CPU backend (a localhost coordinator on a free port), 2 host devices each, share one
4 seeds x 2 learning rates sweep over a mesh of their 4 devices; process 0's result equals, bitwise, the
same command in ONE process with 4 host devices.

Each process trains the runs of its own devices, a batch of 2 per device as the single process's devices
do, so the programs and numbers are the same; only the parameters and metrics cross between the processes
(gloo, jax's CPU collectives). The tests skip, with jax's error, when ``jax.distributed.initialize``
itself fails (no multi-process support in this jax build); any other failure fails them.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxmarl_lab import distributed

ROOT = Path(__file__).resolve().parents[1]
SEEDS, LRS = 4, "1e-4,3e-3"
RUNS = SEEDS * 2
TINY = {"total_steps": 640, "learning_starts": 128, "batch_size": 32, "hidden": 16, "target_update": 4}
ARGS = ["-m", "jaxmarl_lab.distributed", "--env", "two_step", "--algo", "vdn", "--seeds", str(SEEDS),
        "--grid", f"lr={LRS}", *[a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]]
UNAVAILABLE = "jax.distributed.initialize failed"


def _env() -> dict[str, str]:
    """This process's environment (the suite's XLA compile flags) on the CPU backend; ``--cpu-devices`` sets
    the device count."""
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", "")).split()
    return {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_all(commands: dict[str, list[str]], tmp: Path, timeout: float = 300) -> dict[str, tuple[int, str]]:
    """Run ``{name: argv}`` at once (output to files); when one fails or the time is up, the others are
    killed (a process whose peer died would wait for it). ``{name: (return code, stderr)}``."""
    procs = {}
    for name, argv in commands.items():
        with open(tmp / f"{name}.err", "w") as err:
            procs[name] = subprocess.Popen([sys.executable, *argv], env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL,
                                           stderr=err)
    deadline = time.monotonic() + timeout
    try:
        while any(p.poll() is None for p in procs.values()):
            if time.monotonic() > deadline or any(p.poll() not in (None, 0) for p in procs.values()):
                break
            time.sleep(0.2)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
    return {name: (p.returncode, (tmp / f"{name}.err").read_text()) for name, p in procs.items()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("distributed")
    coord = ["--coordinator", f"127.0.0.1:{_free_port()}", "--num-processes", "2", "--timeout", "120"]
    out = _run_all({
        "single": [*ARGS, "--cpu-devices", "4", "--out", str(tmp / "single.npz")],
        "p0": [*ARGS, "--cpu-devices", "2", *coord, "--process-id", "0", "--out", str(tmp / "two.npz")],
        "p1": [*ARGS, "--cpu-devices", "2", *coord, "--process-id", "1"],
    }, tmp)
    for name in ("p0", "p1"):
        code, err = out[name]
        if code and UNAVAILABLE in err:
            pytest.skip(next(line for line in err.splitlines() if UNAVAILABLE in line))
    for name, (code, err) in out.items():
        assert code == 0, f"{name} exited {code}:\n{err[-4000:]}"
    summaries = {name: json.loads([line for line in err.splitlines() if line.startswith('{"process"')][-1])
                 for name, (_, err) in out.items()}
    return {"summary": summaries, **{name: distributed.load(tmp / f"{name}.npz") for name in ("single", "two")}}


def test_two_processes_split_the_sweep_over_their_devices(runs):
    for pid in (0, 1):
        s = runs["summary"][f"p{pid}"]
        assert (s["process"], s["processes"], s["devices"], s["local_devices"]) == (pid, 2, 4, 2)
        assert (s["runs"], s["my_runs"]) == (RUNS, RUNS // 2)
    single = runs["summary"]["single"]
    assert (single["processes"], single["devices"], single["my_runs"]) == (1, 4, RUNS)
    owner = runs["two"]["layout"]  # [run, (process, device id)]
    np.testing.assert_array_equal(owner[:, 0], [0] * (RUNS // 2) + [1] * (RUNS // 2))
    devices = [int(d) for d in owner[::2, 1]]
    assert len(set(devices)) == 4 and all((owner[2 * i:2 * i + 2, 1] == d).all() for i, d in enumerate(devices))
    assert len(set(runs["single"]["layout"][:, 1].tolist())) == 4


def test_two_processes_give_the_single_process_numbers_bitwise(runs):
    one, two = runs["single"], runs["two"]
    assert one["names"] == two["names"] == ("lr",)
    np.testing.assert_allclose(two["points"], [[1e-4], [3e-3]])
    np.testing.assert_array_equal(one["points"], two["points"])
    assert sorted(one["metrics"]) == sorted(two["metrics"]) and "loss" in one["metrics"]
    for k, v in one["metrics"].items():
        assert v.shape[:2] == (2, SEEDS)
        np.testing.assert_array_equal(two["metrics"][k], v, err_msg=k)
    assert sorted(one["params"]) == sorted(two["params"]) and one["params"]
    for k, v in one["params"].items():
        assert v.shape[0] == RUNS
        np.testing.assert_array_equal(two["params"][k], v, err_msg=k)
    # the runs are different runs: every seed and every learning rate
    loss = one["metrics"]["loss"].reshape(RUNS, -1)
    assert all(not np.allclose(loss[r], loss[q]) for r in range(RUNS) for q in range(r))


def test_gather_and_layout_in_one_process():
    devices = jax.devices()[:2]  # 4 rows divide over them
    x = jax.device_put(np.arange(24.0).reshape(4, 6), NamedSharding(Mesh(np.asarray(devices), ("seed",)),
                                                                     PartitionSpec("seed")))
    got = distributed.gather({"a": x})
    assert isinstance(got["a"], np.ndarray)
    np.testing.assert_array_equal(got["a"], np.arange(24.0).reshape(4, 6))
    owner = distributed.layout(x)
    np.testing.assert_array_equal(owner[:, 0], 0)
    np.testing.assert_array_equal(owner[:, 1], np.repeat([d.id for d in devices], 4 // len(devices)))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="coordinator"):
        distributed.initialize(None, num_processes=2)
    with pytest.raises(ValueError, match="name=v1"):
        distributed.main(["--env", "two_step", "--algo", "vdn", "--grid", "lr"])

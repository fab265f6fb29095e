"""The sweep on a simulated multi-device mesh: 4 seeds x 2 learning rates (8 runs) on 4 and on 8 host
devices split over every device and give the numbers of the same sweep on one device.

The host device count is fixed when the backend starts, so each device count is its own subprocess
(``--xla_force_host_platform_device_count``, the CPU backend); the three run at once.

* Each device trains its 8/D runs on its own, so how many devices share the sweep changes no bit: the
  4-device sweep (2 runs per device) equals, BITWISE, its runs trained in pieces of 4 on 2 devices (in the
  8-device subprocess), and the 8-device sweep (1 per device) its runs trained in pieces of 2 on 2 devices
  (in the 4-device subprocess).
* Against the whole sweep on ONE device (its own subprocess) they agree to float tolerance: one device
  runs another XLA program (a batch of 8, unpartitioned; even a batch of 2 on a 1-device mesh differs
  from the partitioned one in the last bits), which rounds differently (measured on XLA:CPU: loss to 1e-7
  and q to 1.2e-6 relative, parameters to 2e-5 relative on values near zero); the discrete metrics
  (episodes, epsilon) are exact.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

SEEDS, LRS = 4, [1e-4, 3e-3]
RUNS = SEEDS * len(LRS)
TINY = {"total_steps": 640, "learning_starts": 128, "batch_size": 32, "hidden": 16, "target_update": 4}
TOL = {"rtol": 1e-5, "atol": 1e-6}
EXACT = ("episodes", "epsilon")
ROOT = Path(__file__).resolve().parents[1]

# argv: spec JSON, output .npz. Writes the sweep's metrics and params, how its params are laid out on the
# devices, and for every k in spec["blocks"] the same runs trained k per device on a mesh of this process's first
# two devices, in consecutive pieces of 2k runs.
WORKER = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners.value import make_train
from jaxmarl_lab.runner import seed_jit, seed_mesh, shard_seeds
from jaxmarl_lab.sweep import seed_keys, sweep

spec, out = json.loads(sys.argv[1]), sys.argv[2]
trainer = make_train(learner_config("two_step", "vdn", spec["tiny"]), envs_jax.make("two_step"))
res = sweep(trainer, seeds=spec["seeds"], grid={"lr": spec["lrs"]})
arrays = {"devices": np.asarray(jax.device_count())}
arrays.update({"metric:" + k: v for k, v in res.metrics.items()})
for i, leaf in enumerate(jax.tree.leaves(res.state.params)):
    arrays[f"param:{i}"] = np.asarray(leaf)
    arrays[f"span:{i}"] = np.asarray(len(leaf.sharding.device_set))
    arrays[f"shards:{i}"] = np.asarray(sorted((s.device.id, s.index[0].start or 0, s.index[0].stop or leaf.shape[0])
                                              for s in leaf.addressable_shards))
keys = jnp.tile(seed_keys(spec["seeds"]), len(spec["lrs"]))
lrs = jnp.repeat(jnp.asarray(spec["lrs"], jnp.float32), spec["seeds"])
for k in spec["blocks"]:
    mesh = seed_mesh(2 * k, jax.devices()[:2])
    fn = seed_jit(trainer.train, mesh)
    outs = [fn(shard_seeds(keys[i:i + 2 * k], mesh), shard_seeds({"lr": lrs[i:i + 2 * k]}, mesh))
            for i in range(0, len(lrs), 2 * k)]
    for name in res.metrics:
        m = np.concatenate([np.asarray(o[1][name]) for o in outs])
        arrays[f"block{k}:metric:{name}"] = m.reshape(res.metrics[name].shape)
    for i, _ in enumerate(jax.tree.leaves(res.state.params)):
        arrays[f"block{k}:param:{i}"] = np.concatenate([np.asarray(jax.tree.leaves(o[0].params)[i]) for o in outs])
np.savez(out, **arrays)
"""


def subprocess_env(devices: int) -> dict[str, str]:
    """This process's environment for a child with ``devices`` CPU host devices: its XLA flags (the
    test suite's compile flags) with the device count replaced, the CPU backend, this suite's persistent
    compilation cache."""
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", "")).split()
    env = {**os.environ, "XLA_FLAGS": " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"]),
           "JAX_PLATFORMS": "cpu"}
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def run_all(commands: list[tuple[list[str], dict[str, str]]], tmp: Path, timeout: float = 300) -> list[tuple[int, str]]:
    """Run the ``(argv, env)`` commands at once in the repository root (stderr to files in ``tmp``); when one
    fails or the time is up the others are killed. ``[(return code, stderr)]``."""
    procs = []
    for i, (argv, env) in enumerate(commands):
        with open(tmp / f"{i}.err", "w") as err:
            procs.append(subprocess.Popen(argv, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err))
    deadline = time.monotonic() + timeout
    try:
        while any(p.poll() is None for p in procs):
            if time.monotonic() > deadline or any(p.poll() not in (None, 0) for p in procs):
                break
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
    return [(p.returncode, (tmp / f"{i}.err").read_text()) for i, p in enumerate(procs)]


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> dict[int, dict[str, np.ndarray]]:
    """``{device count: the worker's arrays}`` for 1, 4 (with the runs 1 per device) and 8 devices (2 per device)."""
    tmp = tmp_path_factory.mktemp("multidevice")
    spec = {"tiny": TINY, "seeds": SEEDS, "lrs": LRS}
    counts = {1: [], 4: [RUNS // 8], 8: [RUNS // 4]}
    commands = [([sys.executable, "-c", WORKER, json.dumps({**spec, "blocks": blocks}), str(tmp / f"d{d}.npz")],
                 subprocess_env(d)) for d, blocks in counts.items()]
    for d, (code, err) in zip(counts, run_all(commands, tmp), strict=True):
        assert code == 0, f"{d} devices: exit {code}\n{err[-4000:]}"
    out = {}
    for d in counts:
        with np.load(tmp / f"d{d}.npz") as z:
            out[d] = {k: z[k] for k in z.files}
        assert int(out[d]["devices"]) == d
    return out


def _names(arrays: dict, prefix: str) -> list[str]:
    return sorted(k[len(prefix):] for k in arrays if k.startswith(prefix))


@pytest.mark.parametrize("devices", [4, 8])
def test_the_sweep_splits_its_runs_over_every_device(sweeps, devices):
    a = sweeps[devices]
    per = RUNS // devices
    leaves = _names(a, "param:")
    assert leaves
    for i in leaves:
        assert int(a[f"span:{i}"]) == devices
        # device d holds runs d * per .. (d + 1) * per - 1 of the flattened (lr x seed) axis
        np.testing.assert_array_equal(a[f"shards:{i}"], [(d, d * per, (d + 1) * per) for d in range(devices)])
    assert a["metric:loss"].shape == (len(LRS), SEEDS, sweeps[1]["metric:loss"].shape[-1])
    # the one-device sweep is not split; the runs are different runs
    assert all(int(sweeps[1][f"span:{i}"]) == 1 for i in leaves)
    loss = a["metric:loss"].reshape(RUNS, -1)
    assert all(not np.allclose(loss[r], loss[q]) for r in range(RUNS) for q in range(r))


@pytest.mark.parametrize("devices", [4, 8])
def test_each_device_trains_its_runs_bitwise_as_two_devices_train_them(sweeps, devices):
    a, other = sweeps[devices], sweeps[12 - devices]  # 4 <-> 8
    block = f"block{RUNS // devices}:"
    for name in _names(a, "metric:"):
        np.testing.assert_array_equal(a[f"metric:{name}"], other[f"{block}metric:{name}"], err_msg=name)
    for i in _names(a, "param:"):
        np.testing.assert_array_equal(a[f"param:{i}"], other[f"{block}param:{i}"], err_msg=f"param {i}")


@pytest.mark.parametrize("devices", [4, 8])
def test_the_split_sweep_gives_the_one_device_sweeps_numbers(sweeps, devices):
    one, a = sweeps[1], sweeps[devices]
    assert _names(a, "metric:") == _names(one, "metric:")
    for name in _names(a, "metric:"):
        if name in EXACT:
            np.testing.assert_array_equal(a[f"metric:{name}"], one[f"metric:{name}"], err_msg=name)
        else:
            np.testing.assert_allclose(a[f"metric:{name}"], one[f"metric:{name}"], **TOL, err_msg=name)
    for i in _names(a, "param:"):
        np.testing.assert_allclose(a[f"param:{i}"], one[f"param:{i}"], **TOL, err_msg=f"param {i}")

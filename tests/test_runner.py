"""The run machinery: chunked == one call, seeds independent of the sweep, bitwise resume,
checkpoint round trips (typed PRNG keys included), the NaN guard and clear errors.

Works with one host device or two (the Makefile sets ``--xla_force_host_platform_device_count=2``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from jaxmarl_lab import checkpoint
from jaxmarl_lab import logging as mlog
from jaxmarl_lab.runner import Trainer, check_metrics, run, seed_mesh, seed_vmap, shard_seeds, train_in_one_call

DIM, BATCH = 3, 8


@struct.dataclass
class ToyState:
    params: dict
    opt_state: optax.OptState
    key: jax.Array  # typed key
    buffer: jax.Array  # uint8, like a replay buffer of grid observations
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class LinReg:
    """Noisy linear regression with SGD; a fresh batch from the state's key every update."""

    num_updates: int = 23
    lr: float = 0.01
    steps_per_update: int = BATCH

    @property
    def opt(self) -> optax.GradientTransformation:
        return optax.sgd(self.lr, momentum=0.5)

    def init(self, key: jax.Array) -> ToyState:
        k_w, key = jax.random.split(key)
        params = {"w": jax.random.normal(k_w, (DIM,)) * 0.1, "b": jnp.zeros(())}
        return ToyState(params, self.opt.init(params), key, jnp.zeros((4, 2), jnp.uint8), jnp.zeros((), jnp.int32))

    def update(self, s: ToyState) -> tuple[ToyState, dict]:
        key, k_x, k_n = jax.random.split(s.key, 3)
        x = jax.random.normal(k_x, (BATCH, DIM)) * 3.0
        y = x @ jnp.arange(1.0, DIM + 1) + 0.5 + 0.1 * jax.random.normal(k_n, (BATCH,))

        def loss_fn(p):
            return jnp.mean((x @ p["w"] + p["b"] - y) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(s.params)
        updates, opt_state = self.opt.update(grads, s.opt_state, s.params)
        params = optax.apply_updates(s.params, updates)
        buffer = s.buffer.at[s.step % 4].set(s.step.astype(jnp.uint8))
        metrics = {"loss": loss, "w0": params["w"][0], "epsilon": jnp.float32(1.0) / (1.0 + s.step)}
        return ToyState(params, opt_state, key, buffer, s.step + 1), metrics


def _keys(n: int, seed: int = 0) -> jax.Array:
    return jax.random.split(jax.random.key(seed), n)


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(tree)]  # fmt: skip


def _assert_tree_equal(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.dtype == y.dtype
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def _files(d) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.glob("metrics_seed*"))}


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*do not divide.*")
        yield


def test_the_runner_takes_any_object_with_the_protocols_init_and_update():
    from jaxmarl_lab.learners.protocol import Trainer as LearnerProtocol

    assert Trainer is LearnerProtocol  # the runner's Trainer is the learner protocol
    toy = LinReg()
    assert all(hasattr(toy, a) for a in ("num_updates", "steps_per_update", "init", "update"))
    assert not isinstance(toy, Trainer)  # no act, info, greedy_returns: the runs below need none of them


def test_chunked_run_equals_one_call():
    t, keys = LinReg(), _keys(4)
    s1, m1 = run(t, keys, chunk=4, out_dir=None, progress=False)  # 23 = 5 * 4 + 3
    s2, m2 = train_in_one_call(t, keys)
    assert sorted(m1) == sorted(m2) == ["epsilon", "loss", "w0"]
    for k in m1:
        assert m1[k].shape == (4, t.num_updates)
        np.testing.assert_allclose(m1[k], m2[k], rtol=1e-6)
    for x, y in zip(_leaves(s1), _leaves(s2), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6)
    assert m1["loss"][:, -1].mean() < m1["loss"][:, 0].mean() / 10  # it learns
    assert int(s1.step[0]) == t.num_updates


def test_seed_of_sweep_equals_single_run():
    t, keys = LinReg(), _keys(4)
    _, sweep = train_in_one_call(t, keys)
    single = jax.jit(lambda k: jax.lax.scan(lambda s, _: t.update(s), t.init(k), None, t.num_updates))
    for i in range(4):
        _, m = single(keys[i])
        for k in sweep:
            # vmapped and single programs may sum in another order: float32 rounding, relative to the scale
            np.testing.assert_allclose(sweep[k][i], np.asarray(m[k]), rtol=1e-5, atol=1e-6 * np.abs(m[k]).max())
    assert not np.allclose(sweep["loss"][0], sweep["loss"][1])  # seeds differ


@pytest.mark.parametrize("num_seeds", [2, 3])
def test_sharding(num_seeds):
    n_dev = len(jax.devices())
    mesh = seed_mesh(num_seeds)
    states = shard_seeds(jax.jit(jax.vmap(LinReg().init))(_keys(num_seeds)), mesh)
    if num_seeds % n_dev == 0:
        assert mesh is not None and mesh.axis_names == ("seed",)
        assert len(states.params["w"].sharding.device_set) == n_dev
    else:
        assert mesh is None
        s, m = run(LinReg(num_updates=4), _keys(num_seeds), chunk=4, out_dir=None, progress=False)
        assert m["loss"].shape == (num_seeds, 4)


def test_seed_vmap_keeps_each_seed_on_its_device():
    """A vmapped while_loop with a per-seed trip count and a top_k: no collective in the program, same values."""

    def f(key, x):
        n = jax.random.randint(key, (), 1, 5)
        y = jax.lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, c[1] * 1.5 + 1.0), (0, x))[1]
        return jax.lax.top_k(y, 3)[0]

    keys = jax.random.split(jax.random.key(0), 4)
    x = jnp.arange(4 * 8, dtype=jnp.float32).reshape(4, 8) % 7
    mesh = seed_mesh(4)
    fn = jax.jit(seed_vmap(f, mesh))
    args = (shard_seeds(keys, mesh), shard_seeds(x, mesh))
    hlo = fn.lower(*args).compile().as_text()
    assert not any(op in hlo for op in ("all-gather(", "all-reduce(", "collective-permute(", "all-to-all("))
    np.testing.assert_array_equal(np.asarray(fn(*args)), np.asarray(jax.vmap(f)(keys, x)))
    assert seed_vmap(f, None)(keys, x).shape == (4, 3)


def test_resume_after_kill_is_bitwise(tmp_path):
    t, keys, cfg = LinReg(), _keys(4), {"lr": 0.01, "name": "toy"}
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    s_full, m_full = run(t, keys, chunk=4, out_dir=full_dir, checkpoint_every=2, progress=False, config=cfg)
    assert checkpoint.latest_step(full_dir / "checkpoints") == t.num_updates

    class Kill(Exception):
        pass

    def kill_after_3_chunks(done, metrics, state):
        if done == 12:
            raise Kill

    with pytest.raises(Kill):
        run(t, keys, chunk=4, out_dir=cut_dir, checkpoint_every=2, progress=False, config=cfg,
            callback=kill_after_3_chunks)  # fmt: skip
    assert checkpoint.latest_step(cut_dir / "checkpoints") == 8  # chunks 1-2 saved, chunk 3 only logged
    assert len((cut_dir / "metrics_seed0.jsonl").read_text().splitlines()) == 12
    with open(cut_dir / "metrics_seed1.csv", "a") as f:
        f.write("13,104,0.5")  # a kill in the middle of writing a row
    with pytest.raises(FileExistsError, match="resume=True"):
        run(t, keys, chunk=4, out_dir=cut_dir, progress=False, config=cfg)
    with pytest.raises(ValueError, match="seed keys"):
        run(t, _keys(4, seed=9), chunk=4, out_dir=cut_dir, progress=False, config=cfg, resume=True)
    with pytest.raises(ValueError, match="lr"):
        run(t, keys, chunk=4, out_dir=cut_dir, progress=False, config={**cfg, "lr": 1.0}, resume=True)

    s_res, m_res = run(t, keys, chunk=4, out_dir=cut_dir, checkpoint_every=2, progress=True, config=cfg, resume=True)
    _assert_tree_equal(s_full, s_res)
    assert _files(full_dir) == _files(cut_dir) and len(_files(full_dir)) == 8
    for k in m_full:
        np.testing.assert_array_equal(m_full[k], m_res[k])
    # resuming a finished run only reads it back
    s_again, m_again = run(t, keys, chunk=4, out_dir=cut_dir, progress=False, config=cfg, resume=True)
    _assert_tree_equal(s_full, s_again)
    for k in m_full:
        np.testing.assert_array_equal(m_full[k], m_again[k])
    # the files say what the history says
    rows = [json.loads(line) for line in (full_dir / "metrics_seed2.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == list(range(1, t.num_updates + 1))
    assert rows[-1]["env_steps"] == t.num_updates * t.steps_per_update
    np.testing.assert_array_equal(np.float32([r["loss"] for r in rows]), m_full["loss"][2])
    header = (full_dir / "metrics_seed2.csv").read_text().splitlines()[0]
    assert header == "update,env_steps,epsilon,loss,w0"


def test_checkpoint_round_trip_bitwise(tmp_path):
    mesh = seed_mesh(2)
    state = {
        "toy": shard_seeds(jax.jit(jax.vmap(LinReg().init))(_keys(2)), mesh),
        "rbg": jax.random.split(jax.random.key(5, impl="rbg"), 2),
        "bf16": jnp.asarray([1.1, -2.3], jnp.bfloat16),
        "flags": (jnp.asarray([True, False]), np.int32(7)),
    }
    meta = {"config": {"lr": 0.1, "layers": [64, 64]}, "chunk": 3, "updates_done": 30, "seeds": [[0, 1], [2, 3]]}
    checkpoint.save(tmp_path, 30, state, meta)
    restored, meta2 = checkpoint.restore(tmp_path, like=state)
    assert meta2 == meta
    _assert_tree_equal(state, restored)
    assert jax.dtypes.issubdtype(restored["toy"].key.dtype, jax.dtypes.prng_key)
    assert jax.random.key_impl(restored["rbg"]) == jax.random.key_impl(state["rbg"])
    if mesh is not None:
        assert restored["toy"].params["w"].sharding == state["toy"].params["w"].sharding
    # a template of shapes works too, and without one the leaves come back by path
    like = jax.eval_shape(lambda: state)
    _assert_tree_equal(state, checkpoint.restore(tmp_path, 30, like=like)[0])
    flat, _ = checkpoint.restore(tmp_path)
    assert jax.dtypes.issubdtype(flat["['rbg']"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(np.asarray(flat["['toy'].params['w']"]), np.asarray(state["toy"].params["w"]))


def test_checkpoint_steps_and_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint.restore(tmp_path / "nothing")
    assert checkpoint.latest_step(tmp_path) is None
    state = {"a": jnp.arange(3.0), "k": jax.random.key(0)}
    for step in (1, 2, 3):
        checkpoint.save(tmp_path, step, state, {"step": step}, max_to_keep=2)
    assert checkpoint.all_steps(tmp_path) == [2, 3]
    with pytest.raises(ValueError, match="already holds step 3"):
        checkpoint.save(tmp_path, 3, state)
    # a step cut short by a kill (orbax's temporary directory) is never the latest
    (tmp_path / "7.orbax-checkpoint-tmp-1234" / "state").mkdir(parents=True)
    assert checkpoint.latest_step(tmp_path) == 3
    assert checkpoint.restore(tmp_path, like=state)[1] == {"step": 3}
    with pytest.raises(FileNotFoundError, match=r"step 7 .*\[2, 3\]"):
        checkpoint.restore(tmp_path, 7, like=state)
    with pytest.raises(checkpoint.CheckpointError, match=r"\['a'\].*float32\[4\]"):
        checkpoint.restore(tmp_path, like={"a": jnp.zeros(4), "k": jax.random.key(0)})
    with pytest.raises(checkpoint.CheckpointError, match=r"\['b'\]"):
        checkpoint.restore(tmp_path, like={**state, "b": jnp.zeros(1)})
    with pytest.raises(checkpoint.CheckpointError, match=r"\['k'\]"):
        checkpoint.restore(tmp_path, like={"a": jnp.zeros(3)})
    with pytest.raises(checkpoint.CheckpointError, match=r"\['k'\]"):
        checkpoint.restore(tmp_path, like={"a": jnp.zeros(3), "k": jax.random.key(0, impl="rbg")})
    checkpoint.save(tmp_path, 8, state)  # the next save clears the stale temporary directory
    assert not (tmp_path / "7.orbax-checkpoint-tmp-1234").exists()


def test_nan_guard_names_the_update(tmp_path):
    t = LinReg(num_updates=40, lr=0.3)  # diverges
    _, m = train_in_one_call(t, _keys(2), nan_guard=False)
    bad = ~np.isfinite(m["loss"]) | ~np.isfinite(m["w0"])
    assert bad.any()
    first = int(np.nonzero(bad.any(0))[0][0]) + 1  # 1-based update index
    seed = int(np.nonzero(bad[:, first - 1])[0][0])
    with pytest.raises(FloatingPointError, match=rf"at update {first} \(seed {seed}"):
        run(t, _keys(2), chunk=7, out_dir=tmp_path, progress=False)
    assert checkpoint.latest_step(tmp_path / "checkpoints") is None or first > 7
    with pytest.raises(FloatingPointError, match=rf"at update {first} \(seed {seed}"):
        train_in_one_call(t, _keys(2))
    # the rows up to the bad chunk are on disk for a post-mortem
    assert len((tmp_path / "metrics_seed0.jsonl").read_text().splitlines()) >= first


def test_check_metrics_and_state_guard():
    m = {"loss": np.float32([[1, 2, np.inf], [1, np.nan, 3]]), "ret": np.float32([[0, 0, 0], [0, 0, 0]])}
    with pytest.raises(FloatingPointError, match=r"'loss' = nan at update 11 \(seed 1"):
        check_metrics(m, first_update=10)
    check_metrics(m, 10, names=["ret"])

    class NaNParams(LinReg):
        def update(self, s):
            s, metrics = super().update(s)
            w = jnp.where(s.step == 4, jnp.nan, s.params["w"])
            return s.replace(params={**s.params, "w": w}), {"ret": jnp.float32(0.0)}

    with pytest.raises(FloatingPointError, match=r"params\['w'\].*after update 4"):
        run(NaNParams(num_updates=8), _keys(2), chunk=2, out_dir=None, progress=False)


def test_metrics_files_round_trip_and_truncate(tmp_path):
    values = np.float32([[0.1, 1e-30, 3.4e38, -0.0, np.nan, np.inf, -np.inf, 1 / 3]])
    w = mlog.MetricsWriter(tmp_path, 1, steps_per_update=10)
    w.append(1, {"x": values[:, :5]})
    w.append(6, {"x": values[:, 5:]})
    w.sync()
    back = mlog.read_metrics(tmp_path, 1)["x"]
    np.testing.assert_array_equal(back.view(np.uint32), values.view(np.uint32))
    lines = (tmp_path / "metrics_seed0.csv").read_text().splitlines()
    assert lines[0] == "update,env_steps,x" and lines[1] == "1,10,0.1" and lines[5] == "5,50,nan"
    with pytest.raises(ValueError, match="columns"):
        w.append(9, {"y": values[:, :1]})
    mlog.truncate(tmp_path, 3)
    assert len(mlog.read_metrics(tmp_path, 1)["x"][0]) == 3
    assert len((tmp_path / "metrics_seed0.csv").read_text().splitlines()) == 4
    with pytest.raises(ValueError, match="fewer"):
        mlog.truncate(tmp_path, 5)
    mlog.truncate(tmp_path, 0)
    assert mlog.read_metrics(tmp_path, 1) == {}


def test_write_json_is_atomic(tmp_path):
    path = tmp_path / "results" / "table.json"
    mlog.write_json(path, {"a": np.float32(0.5), "b": np.arange(3), "c": jnp.ones(2)})
    assert json.loads(path.read_text()) == {"a": 0.5, "b": [0, 1, 2], "c": [1.0, 1.0]}
    with pytest.raises(TypeError):
        mlog.write_json(path, {"bad": object()})
    assert json.loads(path.read_text())["a"] == 0.5  # a failed write leaves the old file
    assert os.listdir(path.parent) == ["table.json"]  # and no temporary file

"""Shared helpers for the environment tests (exposed as session fixtures).

* ``jit_step(grid)``: one jitted ``grid.step`` per ``Grid`` (grids are hashable), so
  every test on the same grid shares a single compilation;
* ``make_bodies(grid, pos, hp=None, walls=())``: hand-painted :class:`Bodies` from a
  ``{slot: (x, y)}`` dict (slots not listed are inactive);
* ``actions(grid, {slot: action})``: an action vector where unlisted slots "stay";
* ``cell(grid, bodies, x, y)``: the id-map code of one map cell;
* ``codes(grid, m)``: the ``[height, width]`` codes of a flat map (read through ``grid.flat``);
* ``sample_actions(key, mask)``: uniform legal actions;
* ``tree_equal(a, b)``: bitwise equality of two pytrees.
"""

from __future__ import annotations

import functools
import os

# XLA flags for the test processes, read when the backend starts (before the first computation); a flag
# already in XLA_FLAGS is left as set there.
# * pytest-xdist runs one worker per core: one XLA intra-op thread each keeps the two from oversubscribing
#   the cores;
# * the suite is compile-bound (tiny worlds and budgets), so programs are compiled for compile speed, not run
#   speed: XLA's fast-compile preset, LLVM at -O0 without its expensive passes, XLA's older loop emitters, one
#   LLVM module per program (not split for parallel codegen) and the plain scheduler (the timings: README).
#   They are the same programs (the learning tests assert the same optima); only the machine code is slower.
os.environ["XLA_FLAGS"] = " ".join(
    [os.environ.get("XLA_FLAGS", "")]
    + [flag for flag in ("--xla_cpu_multi_thread_eigen=false", "--xla_cpu_opt_preset=FAST_COMPILE",
                         "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                         "--xla_cpu_use_fusion_emitters=false", "--xla_cpu_parallel_codegen_split_count=1",
                         "--xla_cpu_enable_concurrency_optimized_scheduler=false")
       if flag.partition("=")[0] not in os.environ.get("XLA_FLAGS", "")]).strip()

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# Programs that several tests compile alike (the same trainer on the same world, the same evaluation)
# compile once per suite run: JAX's persistent cache, shared by the xdist workers. JAXMARL_TEST_CACHE=""
# turns it off.
_CACHE = os.environ.get("JAXMARL_TEST_CACHE", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import envs_jax  # noqa: E402
from envs_jax.grid import Bodies, Grid  # noqa: E402

# The files whose tests take longest (``--durations`` on 2 cores) are collected first: xdist's ``loadfile``
# hands files out in collection order, so a long file that came last would leave the other worker idle.
_LONGEST_FIRST = ("test_experiment.py", "test_udan.py", "test_cli.py", "test_curriculum.py", "test_value.py",
                  "test_coma.py", "test_ppo.py", "test_action_heads.py", "test_contract.py",
                  "test_learner_contract.py", "test_declarations.py", "test_intersection_parity.py",
                  "test_intersection.py", "test_docs.py", "test_multidevice.py", "test_distributed.py",
                  "test_pettingzoo.py", "test_metric_tables.py", "test_takeout.py")


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order


@functools.cache
def _jit_step(grid: Grid):
    return jax.jit(grid.step)


def _make_bodies(grid: Grid, pos: dict, hp: dict | None = None, walls=()) -> Bodies:
    n = grid.n
    p = np.zeros((n, 2), np.int32)
    alive = np.zeros(n, bool)
    for s, xy in pos.items():
        p[s] = xy
        alive[s] = True
    max_hp = np.concatenate([np.full(g.size, g.body.hp, np.float32) for g in grid.groups])
    h = max_hp.copy()
    for s, v in (hp or {}).items():
        h[s] = v
    m = jnp.asarray(grid.base_map())
    if len(walls):
        m = grid.add_walls(m, jnp.asarray(np.asarray(walls, np.int32).reshape(-1, 2)))
    m = grid.paint(m, jnp.asarray(p), jnp.asarray(alive))
    # guard against typos in hand-built layouts: every body must own all of its cells
    painted = _codes(grid, m)
    for g in grid.groups:
        for s in range(g.start, g.stop):
            if alive[s]:
                assert (painted == s).sum() == g.body.width ** 2, f"slot {s} overlaps a wall or another body"
    return Bodies(map=m, pos=jnp.asarray(p), hp=jnp.asarray(h), alive=jnp.asarray(alive))


def _codes(grid: Grid, m) -> np.ndarray:
    ys, xs = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    return np.asarray(m)[np.asarray(grid.flat(np.stack([xs, ys], -1)))]


def _actions(grid: Grid, chosen: dict | None = None) -> jnp.ndarray:
    a = np.concatenate([np.full(g.size, g.body.noop, np.int32) for g in grid.groups])
    for s, v in (chosen or {}).items():
        a[s] = v
    return jnp.asarray(a)


def _cell(grid: Grid, bodies: Bodies, x: int, y: int) -> int:
    return int(np.asarray(bodies.map)[int(grid.flat(np.array([x, y])))])


def _sample_actions(key, mask):
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


def _tree_equal(a, b) -> bool:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


@pytest.fixture(scope="session")
def jit_step():
    return _jit_step


@pytest.fixture(scope="session")
def make_bodies():
    return _make_bodies


@pytest.fixture(scope="session")
def actions():
    return _actions


@pytest.fixture(scope="session")
def cell():
    return _cell


@pytest.fixture(scope="session")
def codes():
    return _codes


@pytest.fixture(scope="session")
def sample_actions():
    return _sample_actions


@pytest.fixture(scope="session")
def tree_equal():
    return _tree_equal


# ----- a two-team world's rule tests: the module sets WORLD (a registered name) and SMALL (its overrides)
@pytest.fixture(scope="module")
def env(request):
    """``make(WORLD, **SMALL)`` of the requesting module."""
    return envs_jax.make(request.module.WORLD, **request.module.SMALL)


@pytest.fixture(scope="module")
def teams(env):
    """The world's jitted ``transition_teams``."""
    return jax.jit(env.transition_teams)


@pytest.fixture(scope="module")
def base(env):
    """A reset state of the world, to paint hand-built scenarios on."""
    return env.reset(jax.random.PRNGKey(0))[0]

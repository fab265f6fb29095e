"""The docs stay true: ``docs/`` is what ``python -m jaxmarl_lab docs`` writes from the code, and every Python
block of the README and of ``docs/`` runs (each in a fresh interpreter, in an empty folder, with the README's
two host devices). The README's blocks use small budgets so that this stays cheap."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from jaxmarl_lab import docs

ROOT = Path(__file__).resolve().parents[1]


def python_blocks() -> list[tuple[str, str]]:
    """``(where, code)`` of every fenced ``python`` block of README.md and docs/**/*.md."""
    files = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    out = []
    for f in files:
        text = f.read_text()
        for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M):
            line = text[:m.start()].count("\n") + 1
            out.append((f"{f.relative_to(ROOT)}:{line}", m.group(1)))
    return out


def test_the_docs_pages_are_the_codes():
    assert docs.stale() == [], "docs/ differs from the code: run `python -m jaxmarl_lab docs`"


def test_a_stale_or_extra_page_is_reported(tmp_path):
    docs.write(tmp_path)
    assert docs.stale(tmp_path) == []
    (tmp_path / "worlds" / "pursuit.md").write_text("old\n")
    (tmp_path / "worlds" / "gone.md").write_text("a world that is no more\n")
    (tmp_path / "learners" / "ppo.md").unlink()
    assert docs.stale(tmp_path) == ["learners/ppo.md", "worlds/gone.md", "worlds/pursuit.md"]
    assert docs.main(["--check", "--out", str(tmp_path)]) == 1
    docs.write(tmp_path)
    assert not (tmp_path / "worlds" / "gone.md").exists() and docs.main(["--check", "--out", str(tmp_path)]) == 0


def test_a_world_page_holds_its_options_and_its_experiments():
    page = (ROOT / "docs" / "worlds" / "intersection.md").read_text()
    assert "| `policy_frequency` | `1` |" in page  # IntersectionConfig's default, with its comment
    assert "### `make exp-intersection`" in page and "| DQN | `single-5Hz` |" in page
    assert "the paper's cooperative reward for every multi-agent row" in page  # a choice of the experiment


BLOCKS = python_blocks()


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("code", [c for _, c in BLOCKS], ids=[w for w, _ in BLOCKS])
def test_every_python_block_runs(code, tmp_path):
    flags = os.environ.get("XLA_FLAGS", "")  # the suite's compile-speed flags (conftest.py), and two host devices
    if "xla_force_host_platform_device_count" not in flags:
        flags += " --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip(), "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}
    cache = jax.config.jax_compilation_cache_dir  # the suite's persistent cache (conftest.py), if on
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]

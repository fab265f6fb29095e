"""Pieces every benchmark script shares: atomic JSON results and timing in a child process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def write_json(path: Path, results: dict) -> None:
    """Write ``results`` to ``path`` atomically (a temporary file, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2))
    os.replace(tmp, path)


def run_child(module: str, name: str, kw: dict[str, Any]) -> dict:
    """``python -m module --child name --child-kw kw`` in a fresh process (its own peak RSS, no compilations
    of the others); the dict it writes to ``--child-out``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, "-m", module, "--child", name, "--child-out", str(out), "--child-kw", json.dumps(kw)]
        proc = subprocess.run(cmd, cwd=Path(__file__).parent.parent, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{name} failed:\n{proc.stderr[-3000:]}")
        return json.loads(out.read_text())

"""The benchmarks' child-process runner: a child that hangs is killed at the watchdog's limit and a
failing one is reported by name, so a stuck peer (JaxMARL's script) cannot hang ``make bench-train``."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `benchmarks` lives at the repo root

from benchmarks.common import run_process  # noqa: E402


def test_a_hung_child_is_killed_at_the_limit(tmp_path):
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="sleeper did not finish in 1 s and was killed"):
        run_process([sys.executable, "-c", "import time; time.sleep(60)"], "sleeper", tmp_path, timeout_s=1)
    assert time.perf_counter() - t0 < 30


def test_a_failing_child_is_named_with_its_stderr(tmp_path):
    with pytest.raises(RuntimeError, match=r"(?s)crasher failed:.*boom"):
        run_process([sys.executable, "-c", "raise SystemExit('boom')"], "crasher", tmp_path, timeout_s=60)


def test_a_finished_child_reports_its_wall_time(tmp_path):
    wall = run_process([sys.executable, "-c", "import time; time.sleep(0.2)"], "napper", tmp_path, timeout_s=60)
    assert 0.2 <= wall < 30


def test_a_skipped_part_keeps_its_last_results_and_their_machine(tmp_path):
    import json

    from benchmarks.common import keep_skipped

    path = tmp_path / "r.json"
    path.write_text(json.dumps({"machine": {"load_average_start": [5.0]}, "load_average_end": [6.0],
                                "pursuit": [{"fps": 1}], "vs_jaxmarl": {"ratio": 1.0}}))
    results = {"machine": {"load_average_start": [0.2]}}
    keep_skipped(results, path, {"pursuit": True, "vs_jaxmarl": False})
    assert results["pursuit"] == [{"fps": 1}] and "vs_jaxmarl" not in results
    assert results["kept_from_previous_run"]["pursuit"] == {"machine": {"load_average_start": [5.0]},
                                                           "load_average_end": [6.0]}
    path.write_text(json.dumps(results))  # kept again: still the machine it was measured on
    again = {"machine": {}}
    keep_skipped(again, path, {"pursuit": True})
    assert again["kept_from_previous_run"]["pursuit"]["load_average_end"] == [6.0]

"""``python -m jaxmarl_lab results``: a train run's row (env, algo, seeds, steps, returns), a published
experiment's profile, runs and main table, the same numbers as JSON, and a clean error for a bad path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxmarl_lab import results
from jaxmarl_lab.cli import main

REPO = Path(__file__).resolve().parents[1]
QUEUE = REPO / "experiments" / "published" / "udan_queue"
TRAIN = ["train", "--env", "two_step", "--algo", "vdn", "--seeds", "2", "--no-progress", "--set", "total_steps=4000",
         "--eval-episodes", "8", "--chunk", "31", "--no-tensorboard"]
QUEUE_ROWS = [["DQN", "-8.27 ± 54.11", "poor"], ["VDN", "194.52 ± 15.35", "poor"],
              ["QMIX", "176.08 ± 44.86", "poor"], ["COMA", "-30.76 ± 52.37", "good"],
              ["GCTDE-UDAN", "71.08 ± 85.32", "state of the art"]]  # its table.md's first table


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "runs" / "two_step_vdn"
    main([*TRAIN, "--out", str(out)])
    return out


def _cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxmarl_lab", "results", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


def test_a_run_and_an_experiment_as_tables(run_dir, capsys):
    res = json.loads((run_dir / "results.json").read_text())
    capsys.readouterr()
    main(["results", str(run_dir.parent), str(QUEUE)])  # a folder of runs, and an experiment
    text = capsys.readouterr().out
    row = next(line for line in text.splitlines() if "two_step_vdn" in line)
    greedy, train = np.asarray(res["greedy_return"]), np.asarray(res["final_train_return"])
    for cell in ("two_step", "vdn", " 2 ", " 62 ", "3,968", f"{greedy.mean():.3f} ± {greedy.std():.3f}",
                 f"{train.mean():.3f} ± {train.std():.3f}", "done"):
        assert cell in row, cell
    assert "experiment queue" in text and "profile full, 5 runs, 5 seeds" in text
    for algo, ours, paper in QUEUE_ROWS:
        assert any(algo in line and ours in line and paper in line for line in text.splitlines()), algo


def test_json_holds_the_same_numbers(run_dir):
    proc = _cli(str(run_dir), str(QUEUE), "--json")
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    res = json.loads((run_dir / "results.json").read_text())
    (r,) = got["runs"]
    assert (r["env"], r["algo"], r["seeds"], r["updates"], r["env_steps"], r["status"]) == (
        "two_step", "vdn", 2, 62, 62 * 64, "done")
    assert r["greedy_return"] == res["greedy_return"] and r["final_train_return"] == res["final_train_return"]
    assert r["greedy_return_mean"] == pytest.approx(np.mean(res["greedy_return"]))
    assert r["final_train_return_std"] == pytest.approx(np.std(res["final_train_return"]))
    (e,) = got["experiments"]
    assert (e["name"], e["profile"], e["runs"], e["runs_done"], e["seeds"]) == ("queue", "full", 5, 5, 5)
    assert e["table"]["columns"] == ["algorithm", "3-5: ours", "3-5: paper"] and e["table"]["rows"] == QUEUE_ROWS
    assert e["table"]["heading"].startswith("Fig. 5(b)")


def test_no_path_lists_the_published_experiments(capsys):
    found = results.main([])
    names = {e["name"] for e in found["experiments"]}
    assert {"queue", "tiger"} <= names
    assert "194.52 ± 15.35" in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["nothing_here", "."])
def test_a_bad_path_is_a_one_line_error_without_a_traceback(tmp_path, bad):
    proc = _cli(str(tmp_path / bad), cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == ""
    (line,) = proc.stderr.splitlines()
    assert line.startswith("python -m jaxmarl_lab results: error: ") and str(tmp_path / bad) in line
    assert ("no such directory" if bad != "." else "is not a train run directory") in line

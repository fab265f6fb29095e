"""The flagship experiment (Table II of the GCTDE-UDAN paper) on its smoke profile: every file is
written, the CSV has one row per model and test, the returns are finite, the markdown table carries
the paper's numbers; bad arguments raise ``ValueError`` before anything trains."""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rich.console import Console

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `experiments` lives at the repo root

from experiments import udan_pursuit as exp  # noqa: E402
from jaxmarl_lab.learners import algorithms  # noqa: E402

# one algorithm per family (the value core, COMA's policy gradient, GCTDE-UDAN): DQN and VDN take
# QMIX's path through the script, and every training program is one more compile (~10 s) in CI
ALGOS = [a for a in ("qmix", "coma", "udan") if a in algorithms()]
SEEDS = exp.PROFILES["smoke"].seeds


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp_pursuit")
    summary = exp.main(["--profile", "smoke", "--algos", ",".join(ALGOS), "--out", str(out)],
                       console=Console(file=io.StringIO(), width=120))
    return out, summary


def test_smoke_writes_every_file(smoke):
    out, summary = smoke
    for name in ("results.csv", "table.md", "curves.png", "curves.csv", "config.json", "wolves.gif"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert all(status == "done" for _, _, status in summary["runs"]), summary["runs"]
    with Image.open(out / "wolves.gif") as gif:
        assert gif.n_frames >= 2
    with Image.open(out / "curves.png") as png:
        assert png.size[0] > 300
    config = json.loads((out / "config.json").read_text())
    assert config["profile"]["name"] == "smoke" and config["seeds"] == SEEDS
    assert config["budget_s"] == 60 and config["wall_s"] > 0
    assert set(config["algorithms"]) == set(ALGOS)
    for info in config["algorithms"].values():
        assert info["updates_per_episode"] > 0 and info["updates"] >= 1
    assert {"jax", "flax", "git_commit"} <= set(config["versions"])
    assert config["gif"]["algo"] in ALGOS


def test_csv_has_a_row_per_model_and_test(smoke):
    out, _ = smoke
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == ["algo", "train", "seed", "test", "return", "n_max", "episodes"]
    keys = {(r["algo"], r["train"], int(r["seed"]), r["test"]) for r in rows}
    assert len(keys) == len(rows)  # no duplicates
    trains = {a: ["10"] if a != "udan" else ["8-20"] for a in ALGOS}
    for algo, counts in trains.items():
        for train in counts:
            for seed in range(SEEDS):
                assert (algo, train, seed, "8-20") in keys, (algo, train, seed)
    tests = exp.PROFILES["smoke"].tests
    if "udan" in ALGOS:  # UDAN is always trained so that it can be tested on more than 20 wolves
        assert all(("udan", "8-20", s, t) in keys for s in range(SEEDS) for t in tests)
    assert {r["test"] for r in rows} <= set(tests) and "8-20" in tests
    assert all(int(r["episodes"]) == exp.PROFILES["smoke"].eval_episodes for r in rows)


def test_returns_are_finite(smoke):
    out, summary = smoke
    returns = np.array([float(r["return"]) for r in csv.DictReader((out / "results.csv").open())])
    assert returns.size and np.isfinite(returns).all()
    curves = list(csv.DictReader((out / "curves.csv").open()))
    assert curves and np.isfinite([float(r["return"]) for r in curves]).all()
    assert all(np.isfinite(r["return"]) for r in summary["results"])


def test_table_has_the_paper_numbers(smoke):
    out, _ = smoke
    text = (out / "table.md").read_text()
    for values in exp.PAPER.values():
        for v in values.values():
            assert f"| {v:g} |" in text, v
    for name in exp.NAMES.values():
        assert f"| {name} |" in text
    assert "43.98" in text and "71" in text and "-0.71" in text
    # ours: mean +- std over seeds in the trained columns
    assert text.count(" ± ") >= len(ALGOS)


def test_table_rows_without_results_still_show_the_paper():
    rows = exp.table_rows([])
    flat = " ".join(" ".join(r) for r in rows)
    for v in ("8.5", "7.91", "6.26", "-0.71", "-0.68", "-0.73", "7.5", "14.32", "3.03", "43.98", "46.18", "34.35",
              "71"):
        assert v in flat.split(), v


@pytest.mark.parametrize("argv, match", [
    (["--algos", "dqn,foo"], "unknown algo"),
    (["--algos", ""], "no algorithm"),
    (["--counts", "0"], "bad wolf count"),
    (["--counts", "10,21"], "bad wolf count"),
    (["--counts", "ten"], "bad wolf count"),
    (["--seeds", "0"], "--seeds"),
    (["--episodes", "0"], "--episodes"),
    (["--set", "no_such_option=1"], "no learner option"),
    (["--set", "foo:lr=1e-3"], "unknown algo"),
])
def test_bad_arguments_raise_value_error(argv, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        exp.main(["--profile", "smoke", "--out", str(tmp_path), *argv], console=Console(file=io.StringIO()))
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


def test_missing_udan_is_reported_and_skipped():
    buf = io.StringIO()
    baselines = ["dqn", "vdn", "qmix", "coma"]
    assert exp.parse_algos("qmix,udan,dqn", available=baselines, console=Console(file=buf)) == ["dqn", "qmix"]
    assert "udan is not available" in buf.getvalue()
    with pytest.raises(ValueError, match="none of the requested"):
        exp.parse_algos("udan", available=baselines, console=Console(file=io.StringIO()))
    assert exp.parse_algos(None, available=baselines) == baselines


def test_set_targets_one_algorithm_or_every_one_that_has_the_option():
    sets = exp.parse_sets(["lr=1e-3", "coma:critic_hidden=32"], ["dqn", "coma"])
    assert sets == {"dqn": {"lr": 1e-3}, "coma": {"lr": 1e-3, "critic_hidden": 32}}
    assert exp.parse_sets(["rollout_len=5"], ["qmix"]) == {"qmix": {"rollout_len": 5}}

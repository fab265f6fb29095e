"""World metrics in the main table (``TableSpec.metric``) and in metric tables (:class:`MetricTable`: a row per
metric, a column per model): on hand-made result rows, and end to end on the hole world's smoke profile (one
run, two seeds), whose world reports ``conflicts``, ``ball_conflicts``, ``hole_conflicts`` and ``in_hole``."""

from __future__ import annotations

import csv
import dataclasses
import io
import math

import numpy as np
import pytest
from rich.console import Console

from jaxmarl_lab.experiment import MetricTable, Options, engine, outputs, registry

HOLE = registry.get("hole")
TEST = "own view"
CONFLICTS = MetricTable(name="conflicts", title="Conflicts per episode", test=TEST,
                        rows=(("all", "conflicts"), ("over balls", "ball_conflicts"), ("balls in", "in_hole")),
                        paper={"dqn": {"V2": (1.5, 0.5, 2.0)}}, caption="Hand-made paper numbers.",
                        observations=("Fewer conflicts with a smaller view.",))
EXP = dataclasses.replace(
    HOLE, table=dataclasses.replace(HOLE.table, metric="conflicts", label="conflicts per episode"),
    metric_tables=(CONFLICTS,),
    profiles={"smoke": dataclasses.replace(HOLE.profiles["smoke"], settings={"dqn": ("V2",)})},
    default_profile="smoke")


def _rows(per: dict[str, list[float]], metrics: bool = True) -> list[dict]:
    """Hand-made result rows of the test: ``{train: [per seed]}`` of conflicts (in_hole: 10 x that, ball
    conflicts: its half), the return ``-100 - value``; and one row of another test without metrics."""
    rows = [{"algo": "dqn", "train": train, "seed": sd, "test": TEST, "return": -100.0 - v, "n_max": 3,
             "episodes": 2, **({"metrics": {"conflicts": v, "ball_conflicts": v / 2, "hole_conflicts": v / 2,
                                            "in_hole": 10 * v}} if metrics else {})}
            for train, vs in per.items() for sd, v in enumerate(vs)]
    return rows + [{"algo": "dqn", "train": "V2", "seed": 0, "test": "other", "return": 1.0, "n_max": 3,
                    "episodes": 2}]


def test_the_main_table_and_a_metric_table_read_world_metrics():
    rows = _rows({"V4L": [4.0, 6.0], "V2": [1.0, 2.0]})
    line = outputs.table_rows(EXP, rows)[0]  # per column: ours, paper
    cols = EXP.table.columns
    assert line[1 + 2 * cols.index("V2")] == outputs.fmt([1.0, 2.0]) == "1.50 ± 6.35"  # conflicts, not the return
    assert line[1 + 2 * cols.index("V4L")] == outputs.fmt([4.0, 6.0])
    assert outputs.summary(rows)[("dqn", "V2", TEST)] == [-101.0, -102.0]  # the generalisation table's return

    text = outputs.metric_markdown(EXP, rows, EXP.profiles["smoke"])
    assert text.startswith("\n## Conflicts per episode") and "Hand-made paper numbers." in text
    assert "Fewer conflicts with a smaller view." in text
    table = [line for line in text.splitlines() if line.startswith("|")]
    # V2 before V4L (the main table's order), a paper column only beside the model the paper has
    assert table[0] == "|  | per-agent DDQN V2 | paper | per-agent DDQN V4L |"
    assert table[2] == "| all | 1.50 ± 6.35 | 1.5 | 5.00 ± 12.71 |"
    assert table[3] == "| over balls | 0.75 ± 3.18 | 0.5 | 2.50 ± 6.35 |"
    assert table[4] == "| balls in | 15.00 ± 63.53 | 2 | 50.00 ± 127.06 |"

    body = list(csv.DictReader(io.StringIO(outputs.metrics_csv(CONFLICTS, rows))))
    assert list(body[0]) == ["algo", "train", "seed", "test", "row", "metric", "value"] and len(body) == 4 * 3
    assert [float(r["value"]) for r in body if r["train"] == "V2" and r["row"] == "balls in"] == [10.0, 20.0]

    head, *lines = list(csv.reader(io.StringIO(outputs.results_csv(rows))))
    assert head == [*outputs.RESULT_COLUMNS, "ball_conflicts", "conflicts", "hole_conflicts", "in_hole"]
    assert lines[0][-3] == "4.0" and lines[-1][-4:] == ["", "", "", ""]  # the other test's row has no metrics


def test_metric_readers_are_checked_and_decide_the_evaluation():
    env = engine.world(EXP, EXP.profiles["smoke"], {})
    engine.check_metrics_known(EXP, env)
    bad = dataclasses.replace(EXP, metric_tables=(dataclasses.replace(CONFLICTS, rows=(("x", "nope"),)),))
    with pytest.raises(ValueError, match="experiment 'hole': metric table 'conflicts' reads metric 'nope'.*in_hole"):
        engine.check_metrics_known(bad, env)
    bad = dataclasses.replace(HOLE, table=dataclasses.replace(HOLE.table, metric="nope"))
    with pytest.raises(ValueError, match="experiment 'hole': the main table .*reads metric 'nope'"):
        engine.check_metrics_known(bad, env)
    with pytest.raises(ValueError, match="metric table 'conflicts' needs a test"):
        dataclasses.replace(EXP, metric_tables=(dataclasses.replace(CONFLICTS, test="nope"),))
    with pytest.raises(ValueError, match="a name no other metric table has"):
        dataclasses.replace(EXP, metric_tables=(CONFLICTS, CONFLICTS))

    assert engine.wants_metrics(EXP, TEST) and not engine.wants_metrics(HOLE, TEST)
    only_main = dataclasses.replace(HOLE, table=EXP.table)
    assert engine.wants_metrics(only_main, TEST)
    assert engine.wants_metrics(dataclasses.replace(HOLE, metric_tables=(CONFLICTS,)), TEST)

    # runs saved before these tables existed (rows without metrics) are evaluated again
    assert engine.missing_metrics(EXP, _rows({"V2": [1.0]})) == []
    old = _rows({"V2": [1.0]}, metrics=False)
    assert engine.missing_metrics(EXP, old) == ["ball_conflicts", "conflicts", "in_hole"]
    assert engine.missing_metrics(only_main, old) == ["conflicts"] and engine.missing_metrics(HOLE, old) == []


class _Trained(BaseException):
    """Raised by a patched training function (not an ``Exception``: the engine does not catch it)."""


def _no_training(*args, **kwargs):
    raise _Trained("the experiment trained again")


def test_a_run_reports_its_world_metrics_in_both_tables(tmp_path, monkeypatch):
    """A run saved without the metrics (the plain declaration) is evaluated again, not retrained, for the tables."""
    plain = dataclasses.replace(EXP, table=HOLE.table, metric_tables=())
    engine.execute(plain, Options(out=tmp_path, gif=False, progress=False), Console(file=io.StringIO()))
    assert next(csv.reader((tmp_path / "results.csv").open())) == list(outputs.RESULT_COLUMNS)
    for name in ("train_program", "run_training"):
        monkeypatch.setattr(engine, name, _no_training)
    buf = io.StringIO()
    summary = engine.execute(EXP, Options(out=tmp_path, gif=False, progress=False), Console(file=buf, width=300))
    assert summary["runs"] == [("dqn", "V2", "done")] and len(summary["reused"]) == 1
    assert "lack the metric(s) ball_conflicts, conflicts, in_hole" in buf.getvalue()
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert len(rows) == 2 and {"conflicts", "in_hole", "ball_conflicts", "hole_conflicts"} <= set(rows[0])
    assert all(math.isfinite(float(r[k])) for r in rows for k in ("return", "conflicts", "in_hole"))
    conflicts = [float(r["conflicts"]) for r in rows]
    md = (tmp_path / "table.md").read_text()
    assert "the greedy policy's conflicts per episode on" in md
    main = next(line for line in md.splitlines() if line.startswith("| per-agent DDQN |"))
    assert main.split(" | ")[1 + 2 * EXP.table.columns.index("V2")] == outputs.fmt(conflicts)
    if outputs.fmt(conflicts) != outputs.fmt([float(r["return"]) for r in rows]):
        assert outputs.fmt([float(r["return"]) for r in rows]) not in main

    body = list(csv.DictReader((tmp_path / "metrics_conflicts.csv").open()))
    assert len(body) == 2 * len(CONFLICTS.rows) and {r["test"] for r in body} == {TEST}
    section = md.split("## Conflicts per episode")[1]
    assert "| per-agent DDQN V2 | paper |" in section
    for label, metric in CONFLICTS.rows:
        values = [float(r["value"]) for r in body if r["row"] == label]
        assert values == pytest.approx([float(r[metric]) for r in rows])
        assert f"| {label} | {outputs.fmt(values)} |" in section
        assert np.mean(values) == pytest.approx(np.mean([float(r[metric]) for r in rows]))


def test_curves_of_a_ratio_and_of_a_trainer_metric():
    from types import SimpleNamespace

    from jaxmarl_lab.experiment.outputs import curve_sources, curve_stem, per_episode

    # one seed, four updates: no episode ends in the first, two in the second, none in the third, one in the fourth
    metrics = {"episodes": np.array([[0, 2, 0, 1]]), "sum/order_steps": np.array([[0.0, 30.0, 0.0, 8.0]]),
               "sum/delivered": np.array([[0.0, 3.0, 0.0, 4.0]]), "loss": np.array([[0.0, 0.5, 0.25, 0.125]])}
    r = SimpleNamespace(metrics=metrics)
    assert curve_sources("order_steps/delivered") == ("sum/order_steps", "sum/delivered")
    assert curve_sources("train/loss") == ("loss",) and curve_sources("delivered") == ("sum/delivered",)
    assert curve_stem("order_steps/delivered") == "order_steps_per_delivered"
    assert curve_stem("train/loss") == "train_loss"
    ratio, ended = per_episode(r, "order_steps/delivered")
    np.testing.assert_allclose(ratio[0, 1:], [10.0, 10.0, 2.0])  # the quotient of the sums, carried over
    assert np.isnan(ratio[0, 0]) and ended[0].tolist() == [False, True, True, True]
    mean, _ = per_episode(r, "delivered")
    np.testing.assert_allclose(mean[0, 1:], [1.5, 1.5, 4.0])  # per episode
    loss, ended = per_episode(r, "train/loss")
    np.testing.assert_allclose(loss[0], [0.0, 0.5, 0.25, 0.125])
    assert ended.all()


def test_maps_average_over_episodes_then_seeds_in_the_experiments_order():
    exp = dataclasses.replace(registry.get("takeout"))
    rows = [{"algo": "dqn", "train": "V6", "seed": s, "test": "own view", "return": 0.0, "episodes": 2,
             "maps": {"locations": [[2.0 * (s + 1), 0.0], [0.0, 4.0]]}} for s in range(2)]
    rows.append({"algo": "manager", "train": "V9", "seed": 0, "test": "own view", "return": 0.0, "episodes": 4,
                 "maps": {"locations": [[4.0, 4.0], [0.0, 0.0]]}})
    rows.append({"algo": "manager", "train": "V9", "seed": 0, "test": "other", "return": 0.0, "episodes": 4,
                 "maps": {"locations": [[9.0, 9.0], [9.0, 9.0]]}})  # not the main table's test: left out
    maps = outputs.model_maps(exp, "locations", rows)
    assert list(maps) == [("manager", "V9"), ("dqn", "V6")]
    np.testing.assert_allclose(maps[("dqn", "V6")], [[1.5, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(maps[("manager", "V9")], [[1.0, 1.0], [0.0, 0.0]])
    lines = outputs.maps_csv(exp, "locations", rows).splitlines()
    assert lines[0] == "algo,train,seed,y,x,value" and len(lines) == 1 + 3 * 4
    assert "dqn,V6,1,0,0,2" in lines
    missing = engine.missing_metrics(exp, [{**rows[0], "maps": {}}])
    assert "locations" in missing

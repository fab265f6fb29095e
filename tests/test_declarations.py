"""Every declared experiment (``experiments/*.py``, ``python -m jaxmarl_lab exp list``) runs its smoke profile end
to end with one algorithm: the results, the table with the paper's column (and its observations where the
paper gives a figure), the curves and the config are written and the returns are finite. The framework
itself is tested on the flagship declaration in ``tests/test_experiment.py``."""

from __future__ import annotations

import csv
import io
import json
import math

import pytest
from rich.console import Console

from jaxmarl_lab.experiment import cli, engine, outputs, registry


def _cheapest(exp) -> str:
    """COMA where declared (its training program compiles fastest), else the first algorithm."""
    names = exp.algo_names
    return "coma" if "coma" in names else names[0]


# the flagship runs its smoke profile in tests/test_experiment.py (with COMA among its algorithms)
@pytest.mark.parametrize("name", sorted(set(registry.experiments()) - {"pursuit"}))
def test_smoke_profile_runs_end_to_end(name, tmp_path):
    exp = registry.get(name)
    algo = _cheapest(exp)
    summary = cli.run(exp, ["--profile", "smoke", "--algos", algo, "--out", str(tmp_path), "--no-gif"],
                      Console(file=io.StringIO(), width=120))
    assert summary["runs"] and all(status == "done" for _, _, status in summary["runs"])
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    smoke = exp.profiles["smoke"]
    assert {r["test"] for r in rows} >= {smoke.tests[0]} and {r["algo"] for r in rows} == {algo}
    assert all(math.isfinite(float(r["return"])) for r in rows)
    table = (tmp_path / "table.md").read_text()
    assert exp.table.title in table
    for col, paper in exp.table.paper.get(algo, {}).items():
        assert (paper if isinstance(paper, str) else f"{paper:g}") in table, (col, paper)
    if exp.table.observations:
        assert exp.table.observations[0] in table
    curves = list(csv.reader((tmp_path / "curves.csv").open()))
    assert len(curves) > 1
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["choices"] == list(exp.choices)
    if exp.curve_metrics:  # training curves per episode of world metrics beside the return's
        ep = list(csv.DictReader((tmp_path / "episode_curves.csv").open()))
        assert ep and set(exp.curve_metrics) <= set(ep[0]) and all(int(r["ended"]) > 0 for r in ep)
        ratios = [n for n in exp.curve_metrics if "/" in n and not n.startswith("train/")]  # undefined before a divisor
        # a trainer metric only some runs report (BC's loss) is blank in the others' rows; world metrics never are
        assert all(r[n] != "" for r in ep for n in exp.curve_metrics if not n.startswith("train/"))
        assert all(any(r[n] != "" for r in ep) for n in exp.curve_metrics)
        assert all(math.isfinite(float(r[n])) for r in ep for n in exp.curve_metrics if n not in ratios and r[n])
        assert all((tmp_path / f"curves_{outputs.curve_stem(n)}.png").stat().st_size > 0 for n in exp.curve_metrics)
    for name in exp.maps:  # heat maps of a 2-D world metric over the test episodes
        assert (tmp_path / f"maps_{name}.png").stat().st_size > 0
        cells = list(csv.DictReader((tmp_path / f"maps_{name}.csv").open()))
        assert cells and {r["algo"] for r in cells} == {algo} and all(float(r["value"]) >= 0 for r in cells)
    for m in (m for m in exp.metric_tables if m.test in smoke.tests):  # a row per world metric (of a test run)
        assert m.title in table
        got = list(csv.DictReader((tmp_path / f"metrics_{m.name}.csv").open()))
        assert {r["row"] for r in got} == {label for label, _ in m.rows}
    if exp.checkpoints is not None and smoke.checkpoints:  # snapshots against the reference (one algorithm's runs)
        got = list(csv.DictReader((tmp_path / "checkpoints.csv").open()))
        trained = {r["train"] for r in rows}
        ref = [r for r in got if r["opponent"] == exp.checkpoints.test]
        assert len(ref) == len(trained) * smoke.seeds_of(algo) * smoke.checkpoints
        assert all(math.isfinite(float(r["value"])) for r in got) and "Through training" in table
        # each snapshot plays the Checkpoints' episodes, at most the profile's test episodes
        assert {int(r["episodes"]) for r in got} == {min(exp.checkpoints.episodes, smoke.eval_episodes)}
        assert (tmp_path / "checkpoints.png").stat().st_size > 0
        for first, second in (p for p in exp.checkpoints.head_to_head if set(p) <= trained):  # every side played
            pairs = [r for r in got if r["opponent"] == f"{second} (head to head)" and r["train"] == first]
            assert len(pairs) == len(exp.checkpoints.sides) * smoke.seeds_of(algo) * smoke.checkpoints
    for c in exp.cell_tables:  # a test split into cells: cells.csv, the tables, a heat map and the bars
        assert c.title in table and (tmp_path / f"heatmap_{c.name}.png").stat().st_size > 0
        assert (tmp_path / f"bars_{c.name}.png").stat().st_size > 0
        cells = list(csv.DictReader((tmp_path / "cells.csv").open()))
        fields = exp.test(c.test).cells
        assert cells and set(fields) <= set(cells[0]) and {r["algo"] for r in cells} == {algo}
        assert c.metric == "return" or all(math.isfinite(float(r[c.metric])) for r in cells)  # a world metric
        whole = {(r["seed"], r["test"]): float(r["return"]) for r in rows}
        for seed in {r["seed"] for r in cells}:  # the cells partition the test's episodes
            mine = [r for r in cells if r["seed"] == seed and r["test"] == c.test]
            n = sum(int(r["episodes"]) for r in mine)
            assert n == smoke.eval_episodes
            assert math.isclose(sum(float(r["return"]) * int(r["episodes"]) for r in mine) / n,
                                whole[(seed, c.test)], rel_tol=1e-5, abs_tol=1e-6)


@pytest.mark.parametrize("name", sorted(registry.experiments()))
def test_every_profile_builds_its_worlds(name):
    """Each profile's world overrides are options of the declared world, for every training setting and test
    (a typo in a profile fails here, not an hour into a run), and the profile's overrides hold in them."""
    exp = registry.get(name)
    for profile in exp.profiles.values():
        overrides = [exp.setting_world(a, s, True) for a, settings in profile.settings.items() for s in settings]
        overrides += [exp.test(t).world for t in profile.tests]
        for over in filter(None, overrides):
            env = engine.world(exp, profile, over)
            assert all(getattr(env.cfg, k) == v for k, v in profile.world.items()), (profile.name, over)


def test_settings_carry_their_own_learner_options_and_curricula():
    """``Experiment.setting_learner`` (a setting's hyperparameters, under ``--set``) and ``setting_stages`` (a
    setting trained through a curriculum, tested on its last stage's world), on the intersection's Table 4."""
    exp = registry.get("intersection")
    settings = {"dqn": ("single-1Hz", "multi-5Hz"), "ippo": ("original", "updated", "bigger", "curriculum")}
    runs = {r.train: r for r in engine.plan_runs(exp, ["dqn", "ippo"], exp.profiles["full"], settings, {})}
    assert (runs["single-1Hz"].config.gamma, runs["multi-5Hz"].config.gamma) == (0.95, 0.9)
    assert (runs["single-1Hz"].config.team_reward, runs["multi-5Hz"].config.team_reward) == (False, True)
    assert runs["original"].config.reward_alpha == 0.0  # the team's mean, as the multi-agent DQN's sum
    assert (runs["single-1Hz"].trainer.steps_per_update, runs["multi-5Hz"].trainer.steps_per_update) == (4, 6)
    assert (runs["original"].config.lr, runs["updated"].config.lr) == (5e-4, 1e-3)
    assert runs["updated"].world["high_speed_reward"] == 0.1 and runs["single-1Hz"].world["initial_vehicle_count"] == 10
    assert (runs["bigger"].config.torso, runs["bigger"].config.lr) == ("mlp:64,512,512,64", 1e-3)
    staged = runs["curriculum"].trainer
    worlds = [t.base.cfg for t in staged.trainers]
    assert [w.n_agents for w in worlds] == [1, 4, 4] and [w.collision_reward for w in worlds] == [-5.0, 0.0, -5.0]
    assert [t.config.reward_alpha for t in staged.trainers] == [0.0, 0.5, 0.5]  # one car: its own is the mean
    assert staged.num_updates == 3 * runs["original"].trainer.num_updates  # each stage PPO's budget
    assert runs["curriculum"].world["n_agents"] == 4 and runs["curriculum"].env.cfg.policy_frequency == 1
    overridden = engine.plan_runs(exp, ["dqn"], exp.profiles["full"], {"dqn": ("single-1Hz",)}, {"dqn": {"gamma": 0.5}})
    assert overridden[0].config.gamma == 0.5  # --set wins over the setting's own

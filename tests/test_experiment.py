"""The experiment framework on the flagship declaration (Table II of the GCTDE-UDAN paper) at its smoke
profile: every file is written, the CSV has one row per model and test, the returns are finite, the
markdown table carries the paper's numbers; bad arguments raise ``ValueError`` before anything trains.
Resuming: every finished run is saved under ``<out>/runs/``, a second invocation reuses them all
(nothing trains, same files), runs trained in pieces give the same table as all at once, saved runs
made with other test settings are evaluated again without training, and saved runs made with other
training settings are an error unless ``--fresh``. ``exp list`` finds the declaration."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from PIL import Image
from rich.console import Console

from jaxmarl_lab.experiment import Checkpoints, cli, engine, outputs, programs, registry, store
from jaxmarl_lab.learners import algorithms

EXP = registry.get("pursuit")
from experiments import udan_pursuit as decl  # noqa: E402  (importable once the registry has put the repo on the path)

SILENT = "8-20 silent"
SMOKE = EXP.profiles["smoke"]
# one algorithm per family (COMA's policy gradient, GCTDE-UDAN on the value core): every training program is
# one more compile (~10 s) in CI, and tests/test_declarations.py runs the other declarations' value learners
ALGOS = [a for a in ("coma", "udan") if a in algorithms()]
SEEDS = SMOKE.seeds
NAMES = [f"{a}_{'8-20' if a == 'udan' else '10'}" for a in ALGOS]  # the runs' directories under <out>/runs
# the runs whose programs compile fastest, for the tests that retrain or re-evaluate (GCTDE-UDAN's evaluation
# programs alone compile for ~30 s; its re-evaluation is checked on its own). Every run here is made with
# --no-progress, so that its training program goes into the suite's compilation cache and a retraining of the
# same run (the pieces test) compiles nothing.
CHEAP = [a for a in ALGOS if a != "udan"]


def _main(argv: list[str], console: Console) -> dict:
    return cli.run(EXP, argv, console)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp_pursuit")
    summary = _main(["--profile", "smoke", "--algos", ",".join(ALGOS), "--out", str(out), "--no-progress"],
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
    assert rows and list(rows[0])[:7] == ["algo", "train", "seed", "test", "return", "n_max", "episodes"]
    # then the world metrics of the tests that keep them (the attacks table's), and COMA's training entropy
    assert {"hits", "misses", "train/entropy"} <= set(rows[0])
    assert all((r["train/entropy"] != "") == (r["algo"] == "coma") for r in rows)
    assert all(float(r["hits"]) >= 0 for r in rows if r["test"] == "8-20")
    keys = {(r["algo"], r["train"], int(r["seed"]), r["test"]) for r in rows}
    assert len(keys) == len(rows)  # no duplicates
    trains = {a: ["10"] if a != "udan" else ["8-20"] for a in ALGOS}
    for algo, counts in trains.items():
        for train in counts:
            for seed in range(SEEDS):
                assert (algo, train, seed, "8-20") in keys, (algo, train, seed)
    tests = SMOKE.tests
    if "udan" in ALGOS:  # UDAN is always trained so that it can be tested on more than 20 wolves
        assert all(("udan", "8-20", s, t) in keys for s in range(SEEDS) for t in tests)
    assert {r["test"] for r in rows} <= {*tests, SILENT} and "8-20" in tests
    assert all(int(r["episodes"]) == SMOKE.eval_episodes for r in rows)


def test_returns_are_finite(smoke):
    out, summary = smoke
    returns = np.array([float(r["return"]) for r in csv.DictReader((out / "results.csv").open())])
    assert returns.size and np.isfinite(returns).all()
    curves = list(csv.DictReader((out / "curves.csv").open()))
    assert curves and np.isfinite([float(r["return"]) for r in curves]).all()
    assert all(np.isfinite(r["return"]) for r in summary["results"])


def test_communicating_runs_are_also_tested_with_every_code_0(smoke):
    out, summary = smoke
    rows = [r for r in csv.DictReader((out / "results.csv").open()) if r["test"] == SILENT]
    talking = {r["algo"] for r in summary["results"] if decl.silenced(engine.learner(EXP, r["algo"], SMOKE, {}))}
    assert {r["algo"] for r in rows} == talking and len(rows) == SEEDS * len(talking)
    if "udan" in ALGOS:
        assert talking == {"udan"}
        assert "codes 0" in (out / "table.md").read_text()
    silent = {int(r["seed"]): float(r["return"]) for r in rows}
    with_codes = {r["seed"]: r["return"] for r in summary["results"] if r["algo"] == "udan" and r["test"] == "8-20"}
    assert silent.keys() == with_codes.keys()  # the same seeds, so the table's difference pairs them


def test_reevaluation_of_the_saved_runs_reproduces_their_test(smoke):  # other episodes: the retest test
    out, summary = smoke
    profile = SMOKE
    same = cli.main(["reevaluate", "pursuit", "--out", str(out), "--profile", "smoke", "--episodes",
                     str(profile.eval_episodes), "--seed", str(EXP.test("8-20").seed)],
                    console=Console(file=io.StringIO(), width=120))
    key = lambda r: (r["algo"], r["train"], int(r["seed"]), r["test"])  # noqa: E731
    saved = {key(r): r["return"] for r in summary["results"] if r["test"] in ("8-20", SILENT)}
    assert {key(r): r["return"] for r in same} == pytest.approx(saved, abs=1e-5)  # the experiment's own test
    assert (out / f"reevaluation_{profile.eval_episodes}x10000.csv").is_file()


def test_only_communicating_learners_are_silenced():
    if "udan" not in algorithms():
        pytest.skip("udan is not registered")
    cfg = engine.learner(EXP, "udan", SMOKE, {})
    quiet = decl.silenced(cfg)
    assert quiet is not None and not quiet.communicate and decl.silenced(quiet) is None
    assert decl.silenced(engine.learner(EXP, "qmix", SMOKE, {})) is None  # no codes to silence


def test_table_has_the_paper_numbers(smoke):
    out, _ = smoke
    text = (out / "table.md").read_text()
    for values in decl.PAPER.values():
        for v in values.values():
            assert f"| {v:g} |" in text, v
    for name in [a.label for a in EXP.algos]:
        assert f"| {name} |" in text
    assert "43.98" in text and "71" in text and "-0.71" in text
    # ours: mean +- std over seeds in the trained columns
    assert text.count(" ± ") >= len(ALGOS)


def test_table_rows_without_results_still_show_the_paper():
    rows = outputs.table_rows(EXP, [])
    flat = " ".join(" ".join(r) for r in rows)
    for v in ("8.5", "7.91", "6.26", "-0.71", "-0.68", "-0.73", "7.5", "14.32", "3.03", "43.98", "46.18", "34.35",
              "71"):
        assert v in flat.split(), v


def test_the_ordering_lines_say_where_the_papers_order_holds():
    def rows(algo, train, returns):
        return outputs.seed_rows(algo, train, "8-20", returns, 20, 4)

    results = [*rows("qmix", "10", [50.0, 52, 51]), *rows("dqn", "10", [60.0, 61, 62]),  # paper QMIX > DQN on 10
               *rows("qmix", "15", [40.0, 41, 42]), *rows("dqn", "15", [39.0, 43, 41]),  # tied on 15
               *rows("udan", "8-20", [70.0, 71, 72])]  # no shared column: the best columns
    lines = outputs.ordering_lines(EXP, results)
    qd = next(line for line in lines if line.startswith("* DQN vs QMIX"))
    assert "on 10: paper QMIX ≥ DQN, ours **reversed**" in qd and "on 15: paper QMIX ≥ DQN, ours **tied**" in qd
    assert "* QMIX vs GCTDE-UDAN: (QMIX 15, GCTDE-UDAN 8-20): paper GCTDE-UDAN ≥ QMIX, ours **holds**" in lines
    assert not any("VDN" in line for line in lines)  # no results, no line


def test_train_metrics_are_each_seeds_mean_over_its_last_tenth_of_updates():
    r = SimpleNamespace(metrics={"entropy": np.stack([np.arange(20.0), np.zeros(20)]), "return": np.zeros((2, 20))})
    got = engine.train_summary(EXP, r)
    assert set(got) == {"train/entropy"} and np.allclose(got["train/entropy"], [18.5, 0.0])


@pytest.mark.parametrize("argv, match", [
    (["--algos", "dqn,foo"], "unknown algo"),
    (["--algos", ""], "no algorithm"),
    (["--train", "0"], "bad wolf count"),
    (["--train", "10,21"], "bad wolf count"),
    (["--train", "ten"], "bad wolf count"),
    (["--seeds", "0"], "--seeds"),
    (["--episodes", "0"], "--episodes"),
    (["--set", "no_such_option=1"], "no learner option"),
    (["--set", "foo:lr=1e-3"], "unknown algo"),
])
def test_bad_arguments_raise_value_error(argv, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        _main(["--profile", "smoke", "--out", str(tmp_path), *argv], console=Console(file=io.StringIO()))
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


def test_missing_udan_is_reported_and_skipped():
    buf = io.StringIO()
    baselines = ["dqn", "vdn", "qmix", "coma"]
    assert engine.parse_algos(EXP, "qmix,udan,dqn", available=baselines, console=Console(file=buf)) == ["dqn", "qmix"]
    assert "udan is not available" in buf.getvalue()
    with pytest.raises(ValueError, match="none of the requested"):
        engine.parse_algos(EXP, "udan", available=baselines, console=Console(file=io.StringIO()))
    assert engine.parse_algos(EXP, None, available=baselines) == baselines


def test_set_targets_one_algorithm_or_every_one_that_has_the_option():
    sets = engine.parse_sets(EXP, ["lr=1e-3", "coma:critic_hidden=32"], ["dqn", "coma"])
    assert sets == {"dqn": {"lr": 1e-3}, "coma": {"lr": 1e-3, "critic_hidden": 32}}
    assert engine.parse_sets(EXP, ["rollout_len=5"], ["qmix"]) == {"qmix": {"rollout_len": 5}}


# ----------------------------------------------------------------------------------------------- resuming


def _run(out: Path, *argv: str) -> tuple[dict, str]:
    buf = io.StringIO()
    summary = _main(["--profile", "smoke", "--out", str(out), "--no-progress", *argv],
                    console=Console(file=buf, width=200))
    return summary, buf.getvalue()


def _copy_runs(src: Path, dst: Path, names: list[str]) -> None:
    for name in names:
        shutil.copytree(src / "runs" / name, dst / "runs" / name)


def _files(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in ("results.csv", "table.md", "curves.csv")}


class _Trained(BaseException):
    """Raised by a patched training function (not an ``Exception``: the script does not catch it)."""


def _no_training(*args, **kwargs):
    raise _Trained("the experiment trained or evaluated again")


def test_every_finished_run_is_saved(smoke):
    out, summary = smoke
    assert sorted(d.name for d in (out / "runs").iterdir()) == sorted(NAMES)  # no temporary leftovers
    rows = list(csv.DictReader((out / "results.csv").open()))
    for name in NAMES:
        d = out / "runs" / name
        assert all((d / f).exists() for f in store.RUN_FILES), name
        meta = json.loads((d / "run.json").read_text())
        cfg = meta["config"]
        assert cfg["profile"] == "smoke" and cfg["seeds"] == SEEDS and cfg["tests"] == list(SMOKE.tests)
        assert cfg["learner"]["algo"] == meta["algo"] and cfg["world"] == SMOKE.world
        assert {"compile_s", "train_s", "env_steps_per_s", "eval_s", "wall_s"} <= set(meta["timing"])
        filled = lambda r: {k: v for k, v in r.items() if v != ""}  # noqa: E731  (others' columns empty here)
        assert [filled(r) for r in csv.DictReader((d / "results.csv").open())] == [
            filled(r) for r in rows if f"{r['algo']}_{r['train']}" == name]
    config = json.loads((out / "config.json").read_text())
    assert config["reused_runs"] == [] and sorted(config["trained_runs"]) == sorted(NAMES)
    assert 0 < config["runs_wall_s"] <= config["experiment_wall_s"] <= config["wall_s"] * 1.01
    assert summary["reused"] == []


def test_a_second_invocation_reuses_every_run(smoke, tmp_path, monkeypatch):
    out, first = smoke
    again = tmp_path / "again"
    shutil.copytree(out, again)
    for name in ("train_program", "run_training", "eval_program", "run_eval"):
        monkeypatch.setattr(engine, name, _no_training)
    summary, text = _run(again, "--algos", ",".join(ALGOS))
    assert sorted(summary["reused"]) == sorted(NAMES) and all(st == "done" for _, _, st in summary["runs"])
    assert text.count(": reused (") == len(ALGOS) and f"{len(ALGOS)} of them finished earlier" in text
    assert _files(again) == _files(out)  # same results.csv, table and curves
    assert summary["runs_wall_s"] == first["runs_wall_s"] and summary["wall_s"] < first["wall_s"] / 2
    assert summary["gif"]["algo"] == first["gif"]["algo"] and summary["gif"]["seed"] == first["gif"]["seed"]
    assert "this invocation" in text and f"summed over the {len(ALGOS)} runs' recorded" in text


def test_runs_saved_before_an_option_existed_are_reused(smoke, tmp_path, monkeypatch):
    """A learner option added since a run was saved (its default is the old behaviour) does not invalidate it."""
    out, _ = smoke
    again = tmp_path / "again"
    shutil.copytree(out, again)
    meta_path = again / "runs" / NAMES[0] / "run.json"
    meta = json.loads(meta_path.read_text())
    learner = meta["config"]["learner"]
    dropped = next(k for k in ("mlp_layers", "critic_steps", "agent_init") if k in learner)
    del learner[dropped]
    meta_path.write_text(json.dumps(meta))
    for name in ("train_program", "run_training", "eval_program", "run_eval"):
        monkeypatch.setattr(engine, name, _no_training)
    summary, _ = _run(again, "--algos", ALGOS[0])
    assert NAMES[0] in summary["reused"]


def test_an_option_whose_default_changed_the_behaviour_fills_saved_runs_with_the_old_one():
    from jaxmarl_lab.learners.udan import UDANConfig

    now = UDANConfig()
    saved = {"learner": {k: v for k, v in store.plain(store.config_dict(now)).items() if k != "mixing"}}
    assert store.with_new_defaults(saved, now)["learner"]["mixing"] == "global"  # saved before group mixing
    assert store.with_new_defaults(saved, now)["learner"]["talk_grad"] is True  # present: kept
    assert store.with_new_defaults({"learner": {"algo": "udan"}}, now)["learner"]["talk_grad"] is True


def test_algos_in_pieces_give_the_same_table_as_all_at_once(smoke, tmp_path):
    out, first = smoke
    pieces = tmp_path / "pieces"
    rest = [n for n in NAMES if not n.startswith("coma")]
    _copy_runs(out, pieces, rest)  # the other runs, finished earlier
    summary, text = _run(pieces, "--algos", "coma", "--no-gif")  # trains COMA alone
    assert sorted(summary["reused"]) == sorted(rest) and "reused (" in text
    assert [r[:2] for r in summary["runs"]] == [r[:2] for r in first["runs"]]
    assert _files(pieces) == _files(out)  # bitwise: training and evaluation are deterministic
    assert summary["table"] == first["table"]
    if "udan" in ALGOS:  # --algos udan on a directory of finished baselines: the full Table II
        summary, _ = _run(pieces, "--algos", "udan", "--no-gif")
        assert sorted(summary["reused"]) == sorted(NAMES) and summary["table"] == first["table"]
        assert _files(pieces) == _files(out)


def test_other_settings_are_an_error_unless_fresh(smoke, tmp_path, monkeypatch):
    out, _ = smoke
    d = tmp_path / "changed"
    _copy_runs(out, d, ["coma_10"])
    with pytest.raises(ValueError, match=r"coma_10: learner\.lr \(saved 0\.0005, now 0\.001\)(.|\n)*--fresh"):
        _run(d, "--algos", "coma", "--set", "coma:lr=1e-3")
    with pytest.raises(ValueError, match=r"coma_10: learner\.lr"):  # a saved run outside --algos: --set reaches it
        _run(d, "--algos", "qmix", "--set", "lr=1e-3")
    assert (d / "runs" / "coma_10" / "run.json").is_file()  # nothing discarded
    monkeypatch.setattr(engine, "train_program", _no_training)
    with pytest.raises(_Trained):  # --fresh: no error, the saved runs are gone and COMA trains again
        _run(d, "--algos", "coma", "--set", "coma:lr=1e-3", "--fresh", "--no-gif")
    assert not (d / "runs").exists()


def test_other_test_episodes_evaluate_the_saved_runs_again_without_training(smoke, tmp_path, monkeypatch):
    out, first = smoke
    d = tmp_path / "retest"
    cheap = CHEAP[:1]  # one run is enough: each of its evaluation programs compiles again for the new episodes
    names = [n for n in NAMES if n.split("_")[0] in cheap]
    _copy_runs(out, d, names)
    for name in ("train_program", "run_training"):
        monkeypatch.setattr(engine, name, _no_training)
    summary, text = _run(d, "--algos", ",".join(cheap), "--episodes", "3", "--no-gif")
    assert sorted(summary["reused"]) == sorted(names) and text.count("evaluating again (eval_episodes") == len(cheap)
    rows = summary["results"]
    assert rows and all(r["episodes"] == 3 for r in rows)
    assert {(r["algo"], r["test"]) for r in rows} == {(r["algo"], r["test"]) for r in first["results"]
                                                       if r["algo"] in cheap}
    # the 8-20 test (and with every code 0) of a run trained now: what the re-evaluation tool reproduces
    fresh = engine.reevaluate(EXP, d, "smoke", episodes=3, seed=EXP.test("8-20").seed,
                              console=Console(file=io.StringIO()))
    key = lambda r: (r["algo"], r["train"], int(r["seed"]), r["test"])  # noqa: E731
    assert {key(r): r["return"] for r in rows if r["test"] in ("8-20", SILENT)} == pytest.approx(
        {key(r): r["return"] for r in fresh}, abs=1e-5)
    for name in names:  # saved with the new test settings, the training and its timings kept
        meta = json.loads((d / "runs" / name / "run.json").read_text())
        old = json.loads((out / "runs" / name / "run.json").read_text())
        assert meta["config"]["eval_episodes"] == 3
        assert meta["retested"]["changed"] == ["eval_episodes (saved 2, now 3)"]
        assert meta["timing"]["train_s"] == old["timing"]["train_s"] and meta["versions"] == old["versions"]
        assert meta["timing"]["wall_s"] > meta["timing"]["train_s"]
    for name in ("eval_program", "run_eval", "evaluate"):  # the same command again evaluates nothing
        monkeypatch.setattr(engine, name, _no_training)
    again, text = _run(d, "--algos", ",".join(cheap), "--episodes", "3", "--no-gif")
    assert "evaluating again" not in text and again["table"] == summary["table"]


def test_more_seeds_train_only_the_missing_ones(smoke, tmp_path, monkeypatch):
    out, _ = smoke
    algo = CHEAP[-1]  # COMA's training program compiles fastest
    more = SEEDS + 2  # SEEDS more seeds: the fixture's training program (in the compilation cache) with other keys
    name = NAMES[ALGOS.index(algo)]
    d = tmp_path / "more"
    _copy_runs(out, d, [name])
    calls = []
    real = engine.train_program
    monkeypatch.setattr(engine, "train_program", lambda *a: calls.append(a[1:3]) or real(*a))
    summary, text = _run(d, "--algos", algo, "--seeds", f"{algo}:{more}", "--no-gif")
    assert calls == [(SEEDS, SEEDS)] and f"{SEEDS} more seed(s), {SEEDS}-{more - 1}" in text  # the new seeds only
    meta = json.loads((d / "runs" / name / "run.json").read_text())
    old = json.loads((out / "runs" / name / "run.json").read_text())
    assert meta["config"]["seeds"] == more and meta["timing"]["extended"]["from_seeds"] == SEEDS
    assert meta["timing"]["train_s"] > old["timing"]["train_s"]
    r = engine.plan_runs(EXP, [algo], SMOKE, None, {algo: {}})[0]
    new = jax.tree.leaves(store.load_params(r, d / "runs" / name, more))
    saved = jax.tree.leaves(store.load_params(r, out / "runs" / name, SEEDS))
    assert all(a.shape[0] == more and np.array_equal(a[:SEEDS], b) for a, b in zip(new, saved, strict=True))
    alone, _, _ = programs.train_seeds(r.trainer, SEEDS, fast_compile=True, base_seed=SEEDS)  # the new seeds alone
    for a, x in zip(new, jax.tree.leaves(alone), strict=True):
        np.testing.assert_allclose(a[SEEDS:], np.asarray(x), rtol=1e-5, atol=1e-6)
    with np.load(d / "runs" / name / "metrics.npz") as m:
        assert m["return"].shape[0] == more
    # every seed evaluated again on the same episodes: the saved seeds score what they scored
    key = lambda x: (x["test"], int(x["seed"]))  # noqa: E731
    now = {key(x): x["return"] for x in meta["results"]}
    assert sorted({s for _, s in now}) == list(range(more))
    assert {k: v for k, v in now.items() if k[1] < SEEDS} == pytest.approx({key(x): x["return"]
                                                                             for x in old["results"]}, abs=1e-4)
    monkeypatch.setattr(engine, "train_program", _no_training)  # the same command again trains nothing
    again, text = _run(d, "--algos", algo, "--seeds", f"{algo}:{more}", "--no-gif")
    assert again["reused"] == [name] and again["table"] == summary["table"]
    with pytest.raises(ValueError, match="seeds"):  # fewer seeds than saved: an error, as any other difference
        _run(d, "--algos", algo, "--seeds", str(SEEDS), "--no-gif")


def test_seeds_per_algorithm():
    prof = SMOKE
    assert engine.parse_seeds(EXP, None, prof)["udan"] == prof.seeds
    per = engine.parse_seeds(EXP, ["udan:4", "3"], prof)  # ALGO:N wins over N whatever the order
    assert per["udan"] == 4 and per["qmix"] == 3
    runs = engine.plan_runs(EXP, ["qmix", "udan"], prof, None, {"qmix": {}, "udan": {}}, per)
    assert [r.seeds for r in runs] == [3, 4] and outputs.seeds_text(runs, EXP) in ("3 (GCTDE-UDAN: 4)", "4 (QMIX: 3)")
    for bad in (["0"], ["udan:x"], ["sarsa:2"]):
        with pytest.raises(ValueError, match="--seeds"):
            engine.parse_seeds(EXP, bad, prof)


def test_unfinished_saves_are_not_reused(smoke, tmp_path):
    out, _ = smoke
    runs = tmp_path / "runs"
    _copy_runs(out, tmp_path, ["coma_10"])
    (runs / ".qmix_10.tmp-12345").mkdir()  # a save killed before its rename
    (runs / ".qmix_10.tmp-12345" / "params").write_bytes(b"")
    (runs / "qmix_10").mkdir()  # a directory without run.json
    buf = io.StringIO()
    assert list(store.load_saved(runs, Console(file=buf, width=200))) == ["coma_10"]
    assert not (runs / ".qmix_10.tmp-12345").exists() and "not a finished run" in buf.getvalue()


def test_config_diff_names_the_dotted_keys():
    saved = {"seeds": 2, "world": {"map_size": 40}, "learner": {"lr": 5e-4, "hidden": 16}}
    now = {"seeds": 2, "world": {}, "learner": {"lr": 1e-3, "hidden": 16, "new": True}}
    assert store.config_diff(saved, saved) == []
    assert store.config_diff(saved, now) == [
        "learner.lr (saved 0.0005, now 0.001)", "learner.new (saved unset, now true)",
        "world.map_size (saved 40, now unset)"]


def test_exp_list_shows_the_declared_experiments():
    buf = io.StringIO()
    cli.main(["list"], console=Console(file=buf, width=200))
    assert "pursuit" in buf.getvalue() and "GCTDE-UDAN" in buf.getvalue()
    with pytest.raises(SystemExit, match="unknown experiment 'nope'"):
        cli.main(["run", "nope"], console=Console(file=io.StringIO()))


def test_train_settings_go_to_the_algorithms_that_have_them():
    per = engine.parse_train(EXP, ["10,15"], SMOKE, ["qmix", "udan"])
    assert per == {"qmix": ("10", "15"), "udan": ("8-20",)}  # a count is not a setting of GCTDE-UDAN
    assert engine.parse_train(EXP, ["udan:8-12"], SMOKE, ["qmix", "udan"])["udan"] == ("8-12",)
    with pytest.raises(ValueError, match="has no training setting"):
        engine.parse_train(EXP, ["udan:10"], SMOKE, ["udan"])


def test_declarations_are_checked():
    with pytest.raises(ValueError, match="table's test"):
        dataclasses.replace(EXP, table=dataclasses.replace(EXP.table, test="nope"))
    with pytest.raises(ValueError, match="need the experiment's Checkpoints"):  # snapshots that nothing would play
        dataclasses.replace(EXP, profiles={**EXP.profiles, "smoke": dataclasses.replace(SMOKE, checkpoints=2)})
    with pytest.raises(ValueError, match="head-to-head pairs"):
        dataclasses.replace(EXP, checkpoints=Checkpoints(test=EXP.table.test, head_to_head=(("qmix", "qmix"),)))


def test_confidence_intervals_use_students_t():
    from jaxmarl_lab.experiment.outputs import ci95, fmt

    assert ci95([1.0, 2.0, 3.0]) == pytest.approx(4.303 / 3**0.5)  # t(0.975, 2 dof) * s / sqrt(n), s = 1
    assert ci95([5.0]) != ci95([5.0]) and fmt([5.0]) == "5.00" and fmt([]) == "—"
    assert fmt([1.0, 2.0, 3.0]) == "2.00 ± 2.48"


def test_publish_copies_a_finished_profile_and_refuses_anything_else(smoke, tmp_path):
    from jaxmarl_lab.experiment.outputs import publish

    out, _ = smoke
    with pytest.raises(ValueError, match="only the 'full' profile"):
        publish(EXP, out, tmp_path / "pub")
    with pytest.raises(ValueError, match="not every run of profile 'smoke' has finished"):
        publish(EXP, out, tmp_path / "pub", profile="smoke")  # the smoke run trained a subset of the algorithms
    files = {p.name for p in publish(dataclasses.replace(EXP, profiles={"smoke": dataclasses.replace(
        SMOKE, settings={a: SMOKE.settings[a] for a in ALGOS})}, default_profile="smoke"), out, tmp_path / "pub")}
    assert {"table.md", "results.csv", "curves.png", "config.json"} <= files and "runs" not in files
    assert (tmp_path / "pub" / "table.md").read_text() == (out / "table.md").read_text()


def _cell_rows(metric: dict[tuple[int, int], list[float]]) -> list[dict]:
    """Hand-made cell rows of one GCTDE-UDAN run on Surrounded's test: ``{(obstacles, agents): [per seed]}`` of the
    target's score, each row's return its negation."""
    return [{"algo": "udan", "train": "1-4", "seed": sd, "test": "cells", "return": -v, "episodes": 3, "n_max": 4,
             "cell": {"n_agents": a, "n_obstacles": o}, "metrics": {"target_score": v, "adjacent": 1.0}}
            for (o, a), per in metric.items() for sd, v in enumerate(per)]


def test_a_cell_table_reads_its_metric_and_lists_every_metric_in_cells_csv():
    """Surrounded's Table V lower half is the target's score (a world metric), the upper half the return."""
    surround = registry.get("surround")
    rows = _cell_rows({(0, 1): [-10.0, -12.0], (0, 2): [-20.0, -22.0]})
    grids = {c.name: outputs._grid(c, rows) for c in surround.cell_tables}
    assert grids["target"][("udan", "1-4")] == {(0, 1): [-10.0, -12.0], (0, 2): [-20.0, -22.0]}
    assert grids["score"][("udan", "1-4")][(0, 2)] == [20.0, 22.0]
    text = outputs.cell_markdown(surround, rows, surround.profiles["smoke"])
    lower = text.split("## Table V (lower half)")[1]
    assert "target's episode score" in lower and outputs.fmt([-20.0, -22.0]) in lower and "-36.838" in lower
    assert "Lowest mean at each n_agents" in lower and "Highest mean at each n_agents" in text.split("lower half")[0]
    head, *body = list(csv.reader(io.StringIO(outputs.cells_csv(surround, rows))))
    assert head == ["algo", "train", "seed", "test", "n_agents", "n_obstacles", "return", "adjacent", "target_score",
                    "episodes"] and len(body) == 4


def test_cell_metrics_are_checked_and_runs_saved_without_them_are_evaluated_again():
    surround = registry.get("surround")
    env = engine.world(surround, surround.profiles["smoke"], {})
    engine.check_metrics_known(surround, env)  # target_score is one of Surrounded's metrics
    bad = dataclasses.replace(surround, cell_tables=(dataclasses.replace(surround.cell_tables[1], metric="nope"),))
    with pytest.raises(ValueError, match="reads metric 'nope'.*target_score"):
        engine.check_metrics_known(bad, env)
    rows = _cell_rows({(0, 1): [-1.0]})
    assert engine.missing_metrics(surround, rows) == []
    old = [{k: v for k, v in r.items() if k != "metrics"} for r in rows]  # saved before metrics were recorded
    assert engine.missing_metrics(surround, old) == ["target_score"]
    assert engine.missing_metrics(EXP, old) == [] and engine.missing_metrics(surround, []) == []


def test_a_test_of_the_runs_own_world_plays_each_training_setting():
    hole = registry.get("hole")
    smoke = hole.profiles["smoke"]
    runs = engine.plan_runs(hole, ["dqn"], smoke, None, {"dqn": {}})
    worlds = {r.train: engine.test_world(hole, r, smoke, "own view").cfg for r in runs}
    assert {k: (c.view, c.observe_load) for k, c in worlds.items()} == {"V2": (2, False), "V4L": (4, True)}
    assert all(engine.test_world(hole, r, smoke, "own view").cfg.map_size == 8 for r in runs)  # the profile's world
    # each setting's own world gets its own evaluation program (one program for both would play V2's view)
    assert len({engine._job_key(hole, r, "own view") for r in runs}) == 2
    assert engine._job_key(EXP, engine.plan_runs(EXP, ["qmix"], SMOKE, None, {"qmix": {}})[0], SMOKE.tests[0])[4:] \
        == (SMOKE.tests[0], json.dumps(dict(EXP.test(SMOKE.tests[0]).world), sort_keys=True, default=str))


def test_settings_with_their_own_networks_get_their_own_evaluation_programs():
    inter = registry.get("intersection")
    full = inter.profiles["full"]
    runs = {r.train: r for r in engine.plan_runs(inter, ["ippo"], full, None, {"ippo": {}})}
    assert runs["bigger"].config.torso != runs["random"].config.torso
    # the same test world (four cars, 5 Hz), other networks: one program for both would be called with the
    # other's parameter tree
    assert engine._job_key(inter, runs["bigger"], "4-agent world") != engine._job_key(inter, runs["random"],
                                                                                       "4-agent world")


def test_episode_curves_carry_the_last_update_with_an_ended_episode_forward():
    run = dataclasses.make_dataclass("R", ["metrics"])({"episodes": np.array([[0, 2, 0, 1]]),
                                                        "sum/conflicts": np.array([[0.0, 6.0, 0.0, 1.0]])})
    values, ended = outputs.per_episode(run, "conflicts")
    assert ended.tolist() == [[False, True, True, True]]
    np.testing.assert_allclose(values, [[np.nan, 3.0, 3.0, 1.0]])
    bad = dataclasses.replace(registry.get("hole"), curve_metrics={"nope": "?"})
    with pytest.raises(ValueError, match="curve_metrics reads metric 'nope'.*conflicts"):
        engine.check_metrics_known(bad, engine.world(bad, bad.profiles["smoke"], {}))


def test_progress_is_shown_while_an_unsharded_program_runs():
    """3 seeds do not split over the 2 host devices, so the program runs on one, where XLA may execute it inside
    the dispatching call: the progress must still be shown while it runs, not only at the end."""
    import time

    from flax import struct

    @struct.dataclass
    class State:
        params: jax.Array

    class Slow:  # 100 updates of ~10 ms each (a host sleep)
        num_updates, steps_per_update = 100, 1

        def init(self, key):
            return State(params=jax.numpy.zeros(()))

        def update(self, s):
            wait = jax.pure_callback(lambda x: (time.sleep(0.01), x)[1], jax.ShapeDtypeStruct((), np.float32),
                                     s.params)
            return State(params=wait + 1.0), {"return": wait}

    progress, seen = programs.Progress(), []
    fn, keys = programs.train_program(Slow(), 3, progress=progress)
    compiled = fn.lower(keys).compile()
    params, metrics, _, snaps = programs.run_training(compiled, keys, Slow(), progress, lambda d, t: seen.append(d))
    assert np.asarray(params).tolist() == [100.0] * 3 and metrics["return"].shape == (3, 100) and snaps is None
    assert any(0 < d < 100 for d in seen)  # shown mid-run
    # snapshots: the parameters after updates 33, 66 and 99 of 100, the same metrics and progress
    progress, seen = programs.Progress(), []
    fn, keys = programs.train_program(Slow(), 2, progress=progress, checkpoints=3)
    params, metrics, _, snaps = programs.run_training(fn.lower(keys).compile(), keys, Slow(), progress,
                                                      lambda d, t: seen.append(d))
    assert np.asarray(snaps).tolist() == [[33.0, 66.0, 99.0]] * 2 and np.asarray(params).tolist() == [100.0] * 2
    assert metrics["return"].tolist() == [list(range(100))] * 2 and any(0 < d < 100 for d in seen)

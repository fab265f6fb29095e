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


def test_time_trainer_gives_every_shared_figure_of_a_tiny_trainer():
    import jax
    import numpy as np

    import envs_jax
    from benchmarks.common import time_trainer
    from jaxmarl_lab.config import learner_config
    from jaxmarl_lab.learners.ppo import make_train

    cfg = learner_config("pursuit", "ippo", dict(num_envs=2, rollout_len=2, torso="mlp", total_steps=2 * 2 * 3))
    seeds = jax.device_count()
    figures, metrics = time_trainer(make_train(cfg, envs_jax.make("pursuit", n_wolves=2)), seeds, chunk=1, repeats=2)
    assert set(figures) == {"seeds", "devices", "sharded", "timed_updates_per_seed", "compile_s", "first_chunk_s",
                            "seconds", "cpu_over_wall", "active_agents", "env_steps_per_s", "agent_steps_per_s",
                            "agent_steps_per_cpu_s", "updates_per_s", "xla_argument_mb", "xla_temp_mb",
                            "peak_rss_mb"}
    assert figures["seeds"] == seeds and figures["sharded"] and figures["timed_updates_per_seed"] == 2
    assert figures["active_agents"] == 2.0
    assert figures["agent_steps_per_s"] == 2.0 * figures["env_steps_per_s"]
    for k in ("compile_s", "first_chunk_s", "seconds", "env_steps_per_s", "agent_steps_per_cpu_s", "updates_per_s",
              "xla_argument_mb", "peak_rss_mb"):
        assert figures[k] > 0, k
    assert np.isfinite(np.asarray(metrics["loss"])).all()


def test_compare_keeps_our_side_when_jaxmarls_fails_and_gives_the_ratios_when_both_run():
    from rich.console import Console

    from benchmarks.common import compare

    con = Console(quiet=True)
    ours = {"env_steps_per_s": 200.0, "env_steps_per_cpu_s": 100.0, "run_s": 1.0, "compile_s": 1.0,
            "train_return": -5.0}

    def hung() -> dict:
        raise RuntimeError("JaxMARL's script did not finish\nits stderr")

    out: dict = {}
    compare(con, out, ("script", hung), ("ours", lambda: dict(ours)))
    assert out["jaxmarl_error"].startswith("JaxMARL's script did not finish") and out["ours"] == ours
    assert "speed_ratio" not in out
    theirs = {**ours, "env_steps_per_s": 100.0, "env_steps_per_cpu_s": 50.0, "run_s": 3.0}
    out = {}
    compare(con, out, ("script", lambda: theirs), ("ours", lambda: dict(ours)))
    assert (out["speed_ratio"], out["speed_ratio_per_cpu_s"], out["wall_ratio_incl_compile"]) == (2.0, 2.0, 2.0)


def test_the_magent2_peer_runs_the_tiger_game_and_counts_both_groups():
    pytest.importorskip("magent2")
    from benchmarks import peers

    r = peers.magent2_tiger(seconds=1.0)
    assert r["env_steps"] > 0 and 0 < r["agent_steps"] <= 40 * r["env_steps"]
    assert r["agent_steps_per_s"] > 0 and r["seconds"] >= 1.0


@pytest.mark.parametrize("world", ["tiger", "queue", "swarm"])
def test_time_ours_times_every_benchmarked_world_on_a_tiny_batch(world):
    import jax

    from benchmarks.bench_env import WORLDS, time_ours

    r = time_ours(2 * jax.device_count(), world=world, steps=2, repeats=1)
    assert r["world"] == world and r["map"] == WORLDS[world]["map_size"]
    assert r["agent_steps_per_s"] > 0 and r["env_steps_per_s"] > 0
    # queue draws 3-5 agents; tiger: 20 tigers + 20 deer (alive); the swarm's 3 + 3 tanks (none dies in 2 steps)
    lo, hi = {"queue": (3, 5), "swarm": (6, 6)}.get(world, (30, 40))
    assert lo <= r["acting_per_env_step"] <= hi

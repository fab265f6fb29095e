"""The command line: train writes a complete run directory, eval restores it, --resume of a
finished run does not retrain, bad options exit with a message, eval renders GIFs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import envs_jax
from jaxmarl_lab import checkpoint, demos
from jaxmarl_lab.cli import greedy_policy, main
from jaxmarl_lab.config import learner_config, parse_overrides
from jaxmarl_lab.learners import make_train

TRAIN = ["train", "--env", "two_step", "--algo", "vdn", "--seeds", "2", "--no-progress", "--set", "total_steps=4000",
         "--eval-episodes", "8", "--chunk", "31", "--checkpoint-every", "1"]
UPDATES = 4000 // 64  # the two_step preset: 32 envs x 2 steps per update


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    files = sorted(run_dir.glob("metrics_seed*")) + sorted((run_dir / "checkpoints").rglob("*"))
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in files if p.is_file()}


@pytest.fixture(scope="module")
def vdn_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "two_step_vdn"
    return out, main([*TRAIN, "--out", str(out)])


def test_train_writes_results_metrics_and_checkpoints(vdn_run):
    out, res = vdn_run
    for name in ("results.json", "run.json", "metrics_seed0.csv", "metrics_seed0.jsonl", "metrics_seed1.csv",
                 "metrics_seed1.jsonl"):
        assert (out / name).is_file(), name
    assert not (out / "metrics_seed2.csv").exists()
    results = json.loads((out / "results.json").read_text())
    assert results["greedy_return"] == res["greedy_return"] and len(results["greedy_return"]) == 2
    assert all(0 <= r <= 8 for r in results["greedy_return"])
    assert results["greedy_return_mean"] == pytest.approx(np.mean(results["greedy_return"]))
    assert len(results["final_train_return"]) == 2
    meta = json.loads((out / "run.json").read_text())
    assert (meta["env"], meta["algo"], meta["seeds"], meta["base_seed"]) == ("two_step", "vdn", 2, 0)
    assert meta["learner"]["total_steps"] == 4000 and meta["learner"]["algo"] == "vdn"
    assert meta["learner"]["gamma"] == 1.0  # the two_step preset under the override
    assert checkpoint.latest_step(out / "checkpoints") == UPDATES
    rows = [json.loads(line) for line in (out / "metrics_seed1.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == list(range(1, UPDATES + 1))
    assert rows[-1]["env_steps"] == UPDATES * 64
    assert {"loss", "return", "epsilon"} <= set(rows[-1])
    csv = (out / "metrics_seed0.csv").read_text().splitlines()
    assert len(csv) == 1 + UPDATES and csv[0].startswith("update,env_steps,")


def test_eval_restores_the_checkpoint_and_reports_greedy_returns(vdn_run, tmp_path):
    out, res = vdn_run
    demo_file = tmp_path / "demos.npz"
    ev = main(["eval", "--checkpoint", str(out), "--episodes", "8", "--demos", str(demo_file), "--demo-steps", "64"])
    # --demos: seed 0's greedy play, 64 steps of 16 envs x 4 (two_step's episodes are 2 steps), loadable for the world
    rec = demos.load(demo_file, envs_jax.make("two_step"))
    assert len(rec["active"]) == 64 and ev["demos"]["episodes"] == 32
    assert len(ev["greedy_return"]) == 2
    # two_step is deterministic and eval uses the same keys as train's evaluation: the same numbers
    np.testing.assert_allclose(ev["greedy_return"], res["greedy_return"], rtol=1e-6)
    assert ev["checkpoint_meta"]["updates_done"] == UPDATES
    assert ev["greedy_return_mean"] == pytest.approx(np.mean(ev["greedy_return"]))


def test_resume_of_a_finished_run_does_not_retrain(vdn_run):
    out, res = vdn_run
    before = _snapshot(out)
    assert len(before) > 4
    again = main([*TRAIN, "--out", str(out), "--resume"])
    assert _snapshot(out) == before
    assert again["greedy_return"] == res["greedy_return"]
    assert again["final_train_return"] == res["final_train_return"]


def test_training_into_an_existing_run_without_resume_is_refused(vdn_run, capsys):
    out, _ = vdn_run
    before = _snapshot(out)
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        main([*TRAIN, "--out", str(out)])
    assert err.value.code == 2
    msg = capsys.readouterr().err
    assert msg.count("\n") == 1 and msg.startswith("python -m jaxmarl_lab train: error: ")
    assert str(out) in msg and "--resume" in msg and "--out" in msg
    assert f"checkpoint step {UPDATES}" in msg
    assert _snapshot(out) == before


def test_an_existing_run_is_refused_in_one_line_without_a_traceback(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics_seed0.csv").write_text("update,env_steps\n")  # a run killed before its first checkpoint
    proc = subprocess.run([sys.executable, "-m", "jaxmarl_lab", *TRAIN, "--out", str(out)], capture_output=True,
                          text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [f"python -m jaxmarl_lab train: error: {out} already holds a run "
                                        "(metrics_seed0.csv): pass --resume to continue it, or choose another "
                                        "--out directory"]
    assert proc.stdout == "" and sorted(p.name for p in out.iterdir()) == ["metrics_seed0.csv"]


@pytest.mark.parametrize(("option", "name"), [("nope=1", "nope"), ("lr=-1", "lr"), ("algo_x=2", "algo_x")])
def test_a_bad_set_option_exits_naming_it(tmp_path, option, name):
    with pytest.raises(SystemExit) as err:
        main([*TRAIN, "--out", str(tmp_path / "run"), "--set", option])
    assert name in str(err.value) and str(err.value).startswith("error:")
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_bad_env_set_and_missing_run_exit_with_a_message(tmp_path):
    with pytest.raises(SystemExit) as err:
        main([*TRAIN, "--out", str(tmp_path / "run"), "--env-set", "n_wolves=3"])
    assert "n_wolves" in str(err.value)
    with pytest.raises(SystemExit) as err:
        main(["eval", "--checkpoint", str(tmp_path / "nothing")])
    assert "run.json" in str(err.value)
    with pytest.raises(SystemExit):  # argparse: unknown algorithm
        main(["train", "--env", "two_step", "--algo", "nope"])


GRU_TINY = ["recurrent=gru", "num_envs=2", "rollout_len=4", "total_steps=16", "buffer_size=32", "batch_size=2",
            "learning_starts=8", "hidden=8", "torso=mlp"]
GRU_WORLD = ["map_size=20", "n_max=3", "n_wolves=(2,3)", "max_steps=10", "minimap=0"]  # no state: a smaller mixer


def test_eval_renders_a_gif_of_a_recurrent_learner(tmp_path):
    out, gif = tmp_path / "qmix_gru", tmp_path / "gru.gif"
    trained = main(["train", "--env", "pursuit", "--algo", "qmix", "--out", str(out), "--no-progress",
                    "--eval-episodes", "0",  # no evaluation after training: the GIF's is the one under test
                    *[a for w in GRU_WORLD for a in ("--env-set", w)], *[a for o in GRU_TINY for a in ("--set", o)]])
    assert trained["greedy_return"] is None and trained["greedy_return_mean"] is None
    meta = json.loads((out / "run.json").read_text())
    assert meta["env_overrides"] == {"map_size": 20, "n_max": 3, "n_wolves": [2, 3], "max_steps": 10, "minimap": 0}
    ev = main(["eval", "--checkpoint", str(out), "--episodes", "1", "--gif", str(gif), "--steps", "6", "--cell", "2"])
    assert ev["gif"] == str(gif) and gif.is_file()
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size == (40, 40)
        total = 0
        for i in range(im.n_frames):
            im.seek(i)
            total += im.info["duration"]
    assert total == 7 * 100  # the reset state and 6 steps (episodes last 10) at 10 frames/s


def test_greedy_policy_of_a_recurrent_learner_carries_its_state():
    env = envs_jax.make("pursuit", **parse_overrides(GRU_WORLD))
    tr = make_train(learner_config("pursuit", "qmix", parse_overrides(GRU_TINY)), env)
    assert tr.info.recurrent
    state = jax.jit(tr.init)(jax.random.key(0))  # one program, not op by op
    policy, carry = greedy_policy(tr, state.params, env.n_max)
    assert carry[0].shape == (1, 3, 8) and bool(carry[1][0])  # zero GRU state, the first step
    ts = jax.tree.map(lambda x: x[0], state.ts)
    step = jax.jit(policy)
    a1, after = step(jax.random.key(1), ts, carry)
    assert jax.tree.structure(after) == jax.tree.structure(carry) and not bool(after[1][0])
    assert np.abs(np.asarray(after[0])).sum() > 0  # the GRU state moved on
    want, _ = tr.act(state.params, state.ts, jax.random.key(1), greedy=True)
    np.testing.assert_array_equal(a1, want[0])  # the first step is the protocol's greedy act from a fresh carry


def test_greedy_policy_of_coma_is_the_policy_argmax_not_a_sample():
    env = envs_jax.make("goal", n_agents=(1, 2), n_max=2)
    tr = make_train(learner_config("goal", "coma", {"num_envs": 4}), env)
    state = jax.jit(tr.init)(jax.random.key(0))  # one program, not op by op
    policy, carry = greedy_policy(tr, state.params, env.n_max)
    ts = jax.tree.map(lambda x: x[0], state.ts)  # the GIF's one episode
    want = jnp.argmax(tr.policy(state.params, ts.obs, ts.action_mask), -1)
    for seed in range(3):  # a sample would differ between keys somewhere
        actions, after = policy(jax.random.key(seed), ts, carry)
        assert (actions == want).all()
        assert after[0] is None and not bool(after[1][0])  # feed-forward: no carry; the next step is not first


def test_set_values_are_python_literals_and_true_false_none_in_any_case():
    from jaxmarl_lab.config import parse_overrides

    got = parse_overrides(["lr=5e-4", "torso=cnn", "double_q=false", "anneal_lr=TRUE", "leader_every=None",
                           "counts=(1, 2)"])
    assert got == {"lr": 5e-4, "torso": "cnn", "double_q": False, "anneal_lr": True, "leader_every": None,
                   "counts": (1, 2)}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["lr"])

"""train writes TensorBoard event files beside the metrics files: one directory per seed, a tag per metric at the
env-steps of every CSV row, the same values; a killed and resumed run holds every step once; --no-tensorboard."""

from __future__ import annotations

import csv
import struct
from pathlib import Path

import numpy as np
import pytest

from jaxmarl_lab import cli

pytest.importorskip("tensorboardX")
from tensorboardX.proto import event_pb2  # noqa: E402

TRAIN = ["train", "--env", "two_step", "--algo", "vdn", "--seeds", "2", "--no-progress", "--set", "total_steps=4000",
         "--eval-episodes", "0", "--chunk", "16", "--checkpoint-every", "2"]
UPDATES = 4000 // 64  # 62 updates of 64 env-steps (test_cli's run): chunks end at 16, 32, 48, 62


class Killed(RuntimeError):
    """The run is killed after a chunk."""


def read_events(directory: Path) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of the scalars in every event file of ``directory`` (TFRecord framing:
    u64 length, u32 crc, payload, u32 crc)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(directory.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def assert_events_match_csv(out: Path, seeds: int = 2) -> None:
    for s in range(seeds):
        with open(out / f"metrics_seed{s}.csv") as f:
            rows = list(csv.DictReader(f))
        events = read_events(out / "tb" / f"seed{s}")
        assert sorted(events) == sorted(set(rows[0]) - {"update", "env_steps"})
        steps = [int(r["env_steps"]) for r in rows]
        assert len(rows) == UPDATES and steps == [64 * u for u in range(1, UPDATES + 1)]
        for tag, points in events.items():
            assert [p[0] for p in points] == steps, tag  # every row once, in order
            np.testing.assert_array_equal(np.float32([p[1] for p in points]), np.float32([r[tag] for r in rows]))


def test_train_writes_an_event_file_per_seed_with_the_csv_rows(tmp_path):
    out = tmp_path / "run"
    cli.main([*TRAIN, "--out", str(out)])
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["seed0", "seed1"]
    assert {"loss", "return", "epsilon"} <= set(read_events(out / "tb" / "seed0"))
    assert_events_match_csv(out)


def test_a_killed_and_resumed_run_holds_every_step_once(tmp_path, monkeypatch):
    out, real_run = tmp_path / "run", cli.run

    def killed_after_48(*args, callback, **kw):  # the metrics and events of 33..48 are past the checkpoint at 32
        def cb(done, metrics, state):
            callback(done, metrics, state)
            if done == 48:
                raise Killed

        return real_run(*args, callback=cb, **kw)

    monkeypatch.setattr(cli, "run", killed_after_48)
    with pytest.raises(Killed):
        cli.main([*TRAIN, "--out", str(out)])
    assert [p[0] for p in read_events(out / "tb" / "seed1")["loss"]] == [64 * u for u in range(1, 49)]
    monkeypatch.setattr(cli, "run", real_run)
    cli.main([*TRAIN, "--out", str(out), "--resume"])
    assert_events_match_csv(out)


def test_no_tensorboard_writes_no_event_files(tmp_path):
    out = tmp_path / "run"
    cli.main([*TRAIN, "--out", str(out), "--no-tensorboard"])
    assert (out / "metrics_seed1.csv").is_file() and not (out / "tb").exists()

"""A run's metrics as TensorBoard event files, read back from the files: the scalars of every
episode, evaluation and train row at its env step, and a resume that drops what an
interrupted session wrote after its checkpoint."""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

from training.rundir import RunDir
from training.tensorboard import TensorBoardLog, row_scalars


def read_scalars(directory: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files in `directory` as TensorBoard shows it: the files in
    order, and at a session start (``purge_step``) the events from that step on dropped."""
    from tensorboardX.proto import event_pb2

    series: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(directory.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            # A TFRecord: length (8 bytes), its CRC (4), the event, the event's CRC (4).
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            if event.session_log.status == event_pb2.SessionLog.START:
                for tag, points in series.items():
                    series[tag] = [(s, v) for s, v in points if s < event.step]
            for value in event.summary.value:
                series.setdefault(value.tag, []).append((event.step, value.simple_value))
    return series


def test_row_scalars_take_numbers_and_booleans_of_known_kinds() -> None:
    row = {"kind": "episode", "episode": 3, "env_steps": 50, "success": True, "return": 1.5,
           "energy_used": math.inf, "episodes": [1, 2], "note": "x"}  # fmt: skip
    assert row_scalars(row) == {"episode/success": 1.0, "episode/return": 1.5}
    assert row_scalars({"kind": "train", "updates": 5, "critic_loss": 0.25}) == {
        "train/critic_loss": 0.25
    }
    assert row_scalars({"kind": "other", "x": 1.0}) == {}


def test_a_later_session_purges_what_the_first_wrote_after_its_step(tmp_path) -> None:
    with TensorBoardLog(tmp_path) as tb:
        for s in range(1, 6):
            tb.write({"kind": "episode", "env_steps": 100 * s, "return": float(s)})
    time.sleep(0.01)
    with TensorBoardLog(tmp_path, purge_step=301) as tb:
        for s in range(4, 8):
            tb.write({"kind": "episode", "env_steps": 100 * s, "return": 10.0 * s})
    assert read_scalars(tmp_path)["episode/return"] == [
        (100, 1.0), (200, 2.0), (300, 3.0), (400, 40.0), (500, 50.0), (600, 60.0), (700, 70.0)
    ]  # fmt: skip
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2


def _metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in RunDir(run_dir).metrics.read_text().splitlines()]


def test_a_run_and_its_resume_write_every_metrics_row_as_scalars(tmp_path) -> None:
    from training import TrainConfig, train

    out = tmp_path / "run"
    cfg = TrainConfig(ray=False, progress=False, env_steps=400, warmup=100, max_steps=60,
                      pretrain_data="none", eval_every=150, eval_episodes=1, log_every=100,
                      rerun="none", out=str(out))  # fmt: skip
    train(cfg)
    # An interrupted later session: rows and events past the checkpoint (400 env steps).
    late = {"kind": "episode", "episode": 999, "env_steps": 450, "return": -1e6,
            "updates": 350}  # fmt: skip
    with open(RunDir(out).metrics, "a", encoding="utf-8") as f:
        f.write(json.dumps(late) + "\n")
    time.sleep(0.01)
    with TensorBoardLog(RunDir(out).tensorboard) as tb:
        tb.write(late)
    train(cfg.replace(out=None, resume=str(out), env_steps=700))

    rows = _metrics(out)
    assert all(r["episode"] != 999 for r in rows if r["kind"] == "episode")
    scalars = read_scalars(RunDir(out).tensorboard)
    episodes = [r for r in rows if r["kind"] == "episode"]
    # Each episode once, at its env step (the values are float32 in the event files).
    assert [s for s, _ in scalars["episode/return"]] == [r["env_steps"] for r in episodes]
    for (_, got), r in zip(scalars["episode/return"], episodes, strict=True):
        assert math.isclose(got, r["return"], rel_tol=1e-6, abs_tol=1e-4)
    train_rows = [r for r in rows if r["kind"] == "train"]
    # 600 updates over both sessions: a row every 100 updates, each with the learner's losses.
    assert [r["updates"] for r in train_rows] == [100, 200, 300, 400, 500, 600]
    assert [s for s, _ in scalars["train/critic_loss"]] == [r["env_steps"] for r in train_rows]
    for got, r in zip(scalars["train/critic_loss"], train_rows, strict=True):
        assert math.isclose(got[1], r["critic_loss"], rel_tol=1e-6)
    evals = [r for r in rows if r["kind"] == "eval"]
    assert evals and [s for s, _ in scalars["eval/mean_success"]] == [r["env_steps"] for r in evals]

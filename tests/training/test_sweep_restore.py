"""A sweep is a Tune experiment in OUT/tune: a driver SIGKILLed mid-sweep leaves it behind, and
running the same command again restores it (`Tuner.restore`): the finished trials stay
finished, the others go on from their checkpoints, and every trial ends with its exact
counts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from training.rundir import RunDir

ROOT = Path(__file__).resolve().parents[2]
STEPS, WARMUP = 600, 100


def _sweep(out: Path, log: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    # Two trials, one at a time (on any number of CPUs): the first finishes, the second is
    # killed with a checkpoint of its own.
    cmd = [sys.executable, "-m", "services.cli", "sweep", "--configs", "eb8",
           "--seeds", "0-1", "--seeds-per-learner", "1", "--max-parallel", "1",
           "--env-steps", str(STEPS), "--warmup", str(WARMUP), "--max-steps", "60",
           "--pretrain-data", "none", "--eval-every", "0", "--checkpoint-every", "150",
           "--out", str(out)]  # fmt: skip
    with open(log, "w") as f:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip


def _dirs(out: Path) -> list[Path]:
    return [out / "eb8" / f"seed{s}" for s in (0, 1)]


@pytest.mark.slow
def test_a_sweep_whose_driver_was_killed_is_restored_by_the_same_command(tmp_path):
    out = tmp_path / "sweep"
    first = _sweep(out, tmp_path / "first.log")
    try:
        # Kill the driver (and its local Ray) once one trial finished and another has a
        # checkpoint of its own but is not done.
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and first.poll() is None:
            rds = [RunDir(d) for d in _dirs(out)]
            done = sum(rd.marker.is_file() for rd in rds)
            partial = sum(rd.has_checkpoint() and not rd.marker.is_file() for rd in rds)
            if done >= 1 and partial >= 1:
                os.killpg(first.pid, signal.SIGKILL)
                break
            time.sleep(0.2)
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    assert first.returncode == -signal.SIGKILL, (tmp_path / "first.log").read_text()[-2000:]
    assert len(list((out / "tune").glob("tune-*/experiment_state-*.json"))) == 1

    second = _sweep(out, tmp_path / "second.log")
    assert second.wait(timeout=900) == 0, (tmp_path / "second.log").read_text()[-3000:]
    log = (tmp_path / "second.log").read_text()
    assert "restoring the Tune experiment" in log
    for d in _dirs(out):
        marker = json.loads(RunDir(d).marker.read_text())
        assert marker["env_steps_done"] == STEPS and marker["updates"] == STEPS - WARMUP
        episodes = [json.loads(line)["episode"] for line in RunDir(d).metrics.read_text()
                    .splitlines() if json.loads(line)["kind"] == "episode"]  # fmt: skip
        assert episodes == list(range(1, marker["episodes"] + 1))
    assert (out / "summary.csv").is_file()

"""A learner that dies is not the end of a run: ``passive-rl train`` (its default options but a
checkpoint every 300 updates) has its learner's process SIGKILLed mid-run, starts the learner
again from the last checkpoint with fresh rollout actors, and finishes with exit code 0 and its
exact env-step and update counts."""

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
STEPS, WARMUP = 1300, 500  # the default warm-up: 800 updates, a checkpoint at 300 and 600


def _learner_pid(root_pid: int) -> int | None:
    import psutil

    try:
        children = psutil.Process(root_pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return None
    for p in children:
        try:
            if "LearnerActor" in " ".join(p.cmdline()):
                return p.pid
        except psutil.Error:
            continue
    return None


@pytest.mark.slow
def test_a_killed_learner_restarts_from_its_checkpoint_and_the_run_finishes_exactly(tmp_path):
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    cmd = [sys.executable, "-m", "services.cli", "train", "--env-steps", str(STEPS),
           "--pretrain-data", "none", "--no-progress", "--rerun", "none",
           "--checkpoint-every", "300", "--out", str(out)]  # fmt: skip
    log = tmp_path / "train.log"
    # The output goes to a file: a pipe nobody reads while the run goes on could fill up.
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
    killed = None
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if RunDir(out).has_checkpoint():  # the first periodic one, at 300 updates
                killed = _learner_pid(proc.pid)
                if killed is not None:
                    os.kill(killed, signal.SIGKILL)
                    break
            time.sleep(0.2)
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = log.read_text()
    assert killed is not None, "the learner was not found while the run went on"
    assert proc.returncode == 0, stderr[-3000:]
    assert "the learner died" in stderr and "starting it again from the last checkpoint" in stderr
    counters = RunDir(out).read_meta()["extra"]["counters"]
    assert counters["env_steps"] == STEPS and counters["updates"] == STEPS - WARMUP
    assert counters["resumes"] == 1
    rows = [json.loads(line) for line in RunDir(out).metrics.read_text().splitlines()]
    episodes = [r["episode"] for r in rows if r["kind"] == "episode"]
    assert episodes == list(range(1, counters["episodes"] + 1))  # each once, none lost
    updates = [r["updates"] for r in rows if r["kind"] == "train"]
    assert updates == list(range(250, STEPS - WARMUP + 1, 250))

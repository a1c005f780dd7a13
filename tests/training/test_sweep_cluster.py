"""A sweep on a real two-node Ray cluster on this host (a head and a worker node, each its own
raylet): the worker node dies while its trial runs, and Tune restarts that trial from its last
checkpoint on the node that is left, so every trial still finishes with its exact counts."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from training import SweepConfig, TrainConfig, sweep
from training.rundir import RunDir

STEPS = 900


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in RunDir(run_dir).metrics.read_text().splitlines()]


def _checkpointed_steps(run_dir: Path) -> int:
    rd = RunDir(run_dir)
    try:
        return int(rd.read_meta()["extra"]["counters"]["env_steps"]) if rd.has_checkpoint() else 0
    except (OSError, ValueError, KeyError):
        return 0  # being replaced right now


@pytest.mark.slow
def test_a_trial_on_a_node_that_dies_restarts_and_every_trial_finishes_exactly(
    tmp_path, monkeypatch
):
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
    worker = cluster.add_node(num_cpus=2)
    monkeypatch.setenv("RAY_ADDRESS", cluster.address)
    out = tmp_path / "sweep"
    trial = TrainConfig(
        warmup=100, max_steps=60, pretrain_data="none", eval_every=0, checkpoint_every=150
    )
    sc = SweepConfig(configs="agnostic,eb8", seeds="0", env_steps=STEPS, out=str(out),
                     seeds_per_learner=1, trial=trial)  # fmt: skip
    dirs = [out / "agnostic" / "seed0", out / "eb8" / "seed0"]
    killed: list[str] = []

    def kill_worker_node() -> None:
        # Both trials run at once, one per node (each needs both CPUs of a node): once both
        # have a checkpoint, the worker node goes, with the trial that runs there.
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if all(0 < _checkpointed_steps(d) < STEPS for d in dirs):
                cluster.remove_node(worker, allow_graceful=False)
                killed.append("worker")
                return
            time.sleep(0.2)

    killer = threading.Thread(target=kill_worker_node, daemon=True)
    killer.start()
    try:
        result = sweep(sc)
    finally:
        killer.join(timeout=1)
        ray.shutdown()
        cluster.shutdown()
    assert killed == ["worker"], "the worker node was never killed while both trials ran"
    assert not result.failures, result.failures
    for d in dirs:
        marker = json.loads(RunDir(d).marker.read_text())
        assert marker["env_steps_done"] == STEPS and marker["updates"] == STEPS - 100
        rows = [r for r in _rows(d) if r["kind"] == "episode"]
        # Every episode once, in order, as in a run that never failed: the rows an
        # interrupted session wrote after its last checkpoint were dropped on resume.
        assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))
        assert marker["episodes"] == len(rows)
        assert rows[-1]["env_steps"] <= STEPS
    meta = [RunDir(d).read_meta()["extra"]["counters"] for d in dirs]
    assert sorted(m["resumes"] for m in meta) == [0, 1], "one trial was restarted, once"

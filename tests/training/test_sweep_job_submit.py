"""``ray job submit ... -- passive-rl sweep ...`` against a real two-node cluster on this host
(a head with the Jobs API and a worker node): the sweep's driver runs as a Ray job on the head,
its trials on both nodes, and its log streams back to the submitting command."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.subprocesses import free_port
from training.rundir import RunDir

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_ray_job_submit_runs_a_sweep_on_the_cluster(tmp_path, monkeypatch):
    from ray.cluster_utils import Cluster

    # The nodes' processes (the dashboard's agents among them) inherit this environment: no
    # RAY_ADDRESS there, or they would start a Ray of their own instead of joining the head.
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ray_cli = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
    port = free_port()
    # The job agent on a port of its own: Ray's default one may be taken by another Ray on
    # this machine, and the Jobs API then answers "No available agent" for ever.
    cluster = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 2, "include_dashboard": True, "dashboard_host": "127.0.0.1",
        "dashboard_port": port, "dashboard_agent_listen_port": free_port()})  # fmt: skip
    cluster.add_node(num_cpus=2)
    out = tmp_path / "sweep"
    try:
        cluster.wait_for_nodes()
        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        cmd = [ray_cli, "job", "submit", "--address", f"http://127.0.0.1:{port}", "--",
               sys.executable, "-m", "services.cli", "sweep", "--configs", "agnostic,eb8",
               "--seeds", "0", "--env-steps", "300", "--warmup", "100", "--max-steps", "60",
               "--pretrain-data", "none", "--eval-every", "0", "--out", str(out)]  # fmt: skip
        deadline = time.monotonic() + 120
        while True:
            res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                                 timeout=900)  # fmt: skip
            # The Jobs API answers before the head's job agent is up; it says so.
            if "No available agent" not in res.stderr or time.monotonic() > deadline:
                break
            time.sleep(2)
    finally:
        cluster.shutdown()
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    assert "succeeded" in res.stdout + res.stderr  # the job's end, as the CLI reports it
    assert "sweep table:" in res.stdout + res.stderr  # the driver's own log, streamed back
    for config in ("agnostic", "eb8"):
        marker = json.loads(RunDir(out / config / "seed0").marker.read_text())
        assert marker["env_steps_done"] == 300 and marker["updates"] == 200

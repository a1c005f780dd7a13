"""`bench.cpu`: the cores each role of a process tree used, from real processes' /proc."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from bench.cpu import ROLES, ProcessTime, cores_by_role, cpu_snapshot, role_of

#: A child that burns `CPU_S` seconds of its own CPU time, says so, then waits idle.
SPIN = (
    "import sys, time\n"
    "while time.process_time() < float(sys.argv[1]): pass\n"
    "print('done', flush=True)\n"
    "sys.stdin.read()\n"
)
CPU_S = 0.3


def test_roles_come_from_the_worker_names_ray_gives():
    assert role_of("ray::LearnerActor.train", 11, driver=10) == "learner"
    assert role_of("ray::LearnerActor", 11, driver=10) == "learner"
    assert role_of("ray::RolloutActor.collect ", 12, driver=10) == "rollout actors"
    assert role_of("/venv/bin/python -m pytest", 10, driver=10) == "driver"
    for other in ("ray::IDLE", "/venv/ray/core/src/ray/raylet/raylet --x", "ray::DashboardAgent"):
        assert role_of(other, 13, driver=10) == "Ray"


def test_a_child_shows_up_with_the_cpu_time_it_burnt_under_its_role():
    before = cpu_snapshot()
    assert before[next(iter(before))].role == "driver"
    t0 = time.perf_counter()
    # argv[0] is what /proc/<pid>/cmdline starts with, as a Ray worker's title does.
    child = subprocess.Popen(
        ["ray::RolloutActor", "-c", SPIN, str(CPU_S)],
        executable=sys.executable,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdout.readline() == "done\n"
        after = cpu_snapshot()
        wall = time.perf_counter() - t0
        assert after[child.pid].role == "rollout actors" and child.pid not in before
        cores = cores_by_role(before, after, wall)
        assert set(cores) == set(ROLES)
        # The child's own CPU seconds (clock ticks: 10 ms each) over the window.
        assert cores["rollout actors"] * wall == pytest.approx(CPU_S, abs=0.05)
        assert cores["learner"] == 0.0
    finally:
        child.kill()
        child.wait()


def test_a_reused_pid_counts_from_zero_and_an_ended_process_counts_nothing():
    before = {
        1: ProcessTime("100", "driver", 5.0),
        2: ProcessTime("200", "learner", 7.0),
        3: ProcessTime("300", "Ray", 1.0),
    }
    after = {
        1: ProcessTime("100", "driver", 6.0),  # 1 s in 2 s
        2: ProcessTime("250", "learner", 0.5),  # a new process under the old pid
    }
    cores = cores_by_role(before, after, 2.0)
    assert cores == {"learner": 0.25, "rollout actors": 0.0, "driver": 0.5, "Ray": 0.0}
    with pytest.raises(ValueError, match="wall_s=0 must be > 0"):
        cores_by_role(before, after, 0)

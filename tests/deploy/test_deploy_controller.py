"""The control loop in-process, with no server: episodes by time limit, hold throughout."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from deploy.controller import ControlSettings, control
from deploy.recording import read_entities
from deploy.subprocesses import free_port


@pytest.mark.slow
def test_episodes_without_server_hold_and_end_by_time_limit(tmp_path, deploy_key):
    port = free_port()
    handler = signal.getsignal(signal.SIGINT)
    rrd = tmp_path / "e.rrd"
    s = control(
        ControlSettings(
            layer=True,
            episodes=2,
            max_episode_s=0.3,
            endpoint=f"tcp/127.0.0.1:{port}",
            rerun=f"save:{rrd}",
            summary=str(tmp_path / "s.json"),
            duration=60,
            timing=str(tmp_path / "t.npz"),
            key=str(deploy_key),
        )
    )
    assert signal.getsignal(signal.SIGINT) is handler  # restored
    assert s["exit"] == "episodes" and s["error"] is None
    assert s["auth"]["mode"] == "hmac-sha256"
    assert s["episodes"] == 2 and s["episode_end"] == {"time_limit": 2}
    assert s["ticks"] == 600  # 2 x 300 ticks, whatever the timing
    assert s["actions_applied"] == 0 and s["hold_ticks"] == s["ticks"]
    assert s["observations_published"] == 6  # 10 Hz: ticks 0, 100, 200 of each episode
    assert (tmp_path / "s.json").is_file()
    # Timing: one period per pair of consecutive ticks, none across the reset; no actions.
    t = s["timing"]
    assert t["tick_period_ms"]["n"] == 598 and t["obs_to_action_ms"]["n"] == 0
    assert t["period_error_ms"]["p50"] is not None and t["action_age_ms"]["p99"] is None
    raw = np.load(tmp_path / "t.npz")
    assert raw["tick_period_ns"].shape == (598,) and raw["tick_period_ns"].min() > 0
    # Every tick's work; a wake-up lateness per period (the sleep's overshoot).
    assert raw["tick_work_us"].shape == (598,) and raw["tick_work_us"].max() > 0
    assert raw["wake_late_us"].shape == (598,) and raw["wake_late_us"].min() >= 0
    assert raw["obs_to_action_ns"].shape == (0,) and raw["action_age_us"].shape == (0,)
    assert s["rerun"]["sink"] == f"save:{rrd}"
    rows = read_entities(rrd)
    assert rows["/tank/energy"] == 600
    assert rows["/episode/index"] == 2  # episodes 0 and 1 started
    assert rows["/events"] == 5  # started; episode 0 start, end; episode 1 start, end
    assert read_entities(rrd, static=True)["/maze/walls"] == 1
    # The robot in 3-D at 50 Hz: every body's pose, the tool path and the contact force.
    assert rows["/world/link7"] == rows["/world/tool_path"] == rows["/world/contact_force"] == 30
    assert read_entities(rrd, static=True)["/world/link7/geoms/capsules"] == 1


def test_paused_gc_collects_only_when_asked():
    import gc

    from deploy.realtime import collect_if_due, paused_gc

    class Cycle:
        def __init__(self) -> None:
            self.me = self

    enabled = gc.isenabled()
    with paused_gc():
        assert not gc.isenabled()
        threshold = gc.get_threshold()[0]
        assert collect_if_due() is None  # everything was collected and frozen on entry
        cycles = [Cycle() for _ in range(threshold + 10)]
        del cycles  # cyclic garbage the automatic collector would have taken by now
        assert gc.get_count()[0] > threshold
        assert collect_if_due() == 0
        assert gc.get_count()[0] < threshold
        assert collect_if_due() is None
    assert gc.isenabled() == enabled


def test_locked_memory_locks_or_says_why_and_unlocks_after():
    """mlockall where permitted (as root here); otherwise the reason, never an exception."""
    from deploy.realtime import locked_memory

    def locked_kb() -> int:
        with open("/proc/self/status", encoding="ascii") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmLck:"))

    with locked_memory("off") as got:
        assert got == "off"
    with locked_memory("auto") as got:
        inside = locked_kb()
        assert got.startswith(("locked", "not locked ("))
        if got.startswith("locked"):
            assert inside > 0  # the pages really are locked
    assert locked_kb() == 0  # and released with the block


def test_pinned_cpu_pins_the_thread_and_restores_it():
    import os

    from deploy.controller import ControlSettings
    from deploy.realtime import pinned_cpu

    allowed = sorted(os.sched_getaffinity(0))
    with pinned_cpu("off") as got:
        assert got == "off" and sorted(os.sched_getaffinity(0)) == allowed
    with pinned_cpu("auto") as got:
        if len(allowed) > 1:
            assert got == f"cpu {allowed[-1]}" and os.sched_getaffinity(0) == {allowed[-1]}
        else:
            assert got.startswith("not pinned")
    assert sorted(os.sched_getaffinity(0)) == allowed
    with pinned_cpu("auto", allowed[0]) as got:
        assert got == f"cpu {allowed[0]}" and os.sched_getaffinity(0) == {allowed[0]}
    assert sorted(os.sched_getaffinity(0)) == allowed
    bad = max(allowed) + 1
    with pytest.raises(ValueError, match=f"--cpu={bad} is not one of"):
        ControlSettings(cpu=bad)
    with pytest.raises(ValueError, match="not with --realtime off"):
        ControlSettings(cpu=allowed[0], realtime="off")


@pytest.mark.slow
def test_a_loop_without_slack_still_answers_its_live_counters(tmp_path, deploy_key, monkeypatch):
    """An overloaded loop (here: no tick ever leaves the slack the info reply waits for) still
    answers a live-counters query, at most every INFO_MAX_WAIT_NS: the controller can be
    watched exactly when it is in trouble."""
    import json
    import threading
    import time

    import zenoh

    from deploy import controller, protocol
    from deploy.transport import session_config

    monkeypatch.setattr(controller, "PUMP_SLACK_NS", 10**12)  # never any slack
    port, listen = free_port(), free_port()
    stop = threading.Event()
    out: dict = {}
    settings = ControlSettings(
        layer=True,
        endpoint=f"tcp/127.0.0.1:{port}",
        listen=f"tcp/127.0.0.1:{listen}",
        duration=300,
        key=str(deploy_key),
    )
    runner = threading.Thread(target=lambda: out.update(control(settings, stop)), daemon=True)
    runner.start()
    key = protocol.keys(protocol.DEFAULT_PREFIX)["control_info"]
    live = None
    try:
        with zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{listen}"])) as monitor:
            end = time.monotonic() + 120
            while live is None and time.monotonic() < end and runner.is_alive():
                for reply in monitor.get(key, timeout=1.0):
                    if reply.ok is not None:
                        live = json.loads(reply.ok.payload.to_bytes())
    finally:
        stop.set()
        runner.join(timeout=60)
    assert live is not None and live["running"] and live["ticks"] > 0, out
    assert out["exit"] == "stopped", out


def test_the_peg_task_in_the_control_core():
    """--task peg-in-hole: the core runs the peg's env, a normalised action maps to the
    peg's bounds (1 cm steps, not the maze's 3 cm), success is the insertion."""
    from deploy.core import ControlCore

    core = ControlCore("eb6-ef5", layer=True, task="peg-in-hole")
    assert type(core.env).__name__ == "PassivePegInHoleEnv"
    tip = core.env.data.site_xpos[core.env.scene.tip_site].copy()
    core.apply(np.array([1.0, -1.0, -1.0, 1.0]))
    np.testing.assert_allclose(core.env.setpoint - tip, [0.01, -0.01, -0.01], atol=1e-9)
    assert core.env.commanded_gains.k_action == (1000.0, 1000.0, 1000.0)
    assert not core.in_goal()
    lay = core.env.layout
    core.env.reset(seed=0, options={"start": np.array([*lay.center, lay.top_z + 0.008])})
    for _ in range(3000):  # pressed straight down on the axis: in
        core.apply(np.array([0.0, 0.0, -0.6, 0.5]))
        for _ in range(10):
            core.tick()
        if core.in_goal():
            break
    assert core.in_goal()


@pytest.mark.slow
def test_control_runs_the_peg_task_without_the_maze_in_the_recording(tmp_path, deploy_key):
    port = free_port()
    rrd = tmp_path / "peg.rrd"
    s = control(
        ControlSettings(
            task="peg-in-hole",
            episodes=1,
            max_episode_s=0.2,
            endpoint=f"tcp/127.0.0.1:{port}",
            rerun=f"save:{rrd}",
            duration=60,
            key=str(deploy_key),
        )
    )
    assert s["exit"] == "episodes" and s["error"] is None and s["settings"]["task"] == "peg-in-hole"
    assert s["episode_end"] == {"time_limit": 1} and s["ticks"] == 200
    static = read_entities(rrd, static=True)
    assert "/maze/walls" not in static and "/world/table/geoms/boxes" in static
    assert read_entities(rrd)["/world/tool"] == 10  # 200 ticks at 50 Hz

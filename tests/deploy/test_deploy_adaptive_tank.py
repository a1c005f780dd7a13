"""The self-adaptive tank (``ad<B>``, ``ad<B>-ef<F>``) in the control process's summary and in
the control and training recordings: the adapted level and flow limit next to the outer tank."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from deploy.controller import ControlSettings, control
from deploy.core import ControlCore
from deploy.recording import (
    ADAPTIVE_SCALARS,
    SCALARS,
    EnergyRecorder,
    read_blueprint,
    read_entities,
    read_scalars,
)
from deploy.subprocesses import free_port

FIXED_KEYS = {"energy", "e_up", "edot_low"}


def test_core_reports_the_adapted_tank_of_every_decision():
    core = ControlCore("ad6-ef5", layer=True, seed=3)
    env = core.env
    rng = np.random.default_rng(0)
    s = core.tank_summary()
    # The outer tank of the config, the adapted values of the reset's decision.
    assert s["e_up"] == 6.0 and s["edot_low"] == -0.5 and s["energy"] == pytest.approx(6.0)
    assert s["decisions"] == 1 and s["level"] == env.tank.params.e_up
    levels, flows = [s["level"]], [s["flow_limit"]]
    for k in range(12):
        core.apply(rng.uniform(-1.0, 1.0, 4))
        for _ in range(100):
            core.tick()
        s = core.tank_summary()
        tank = env.tank  # the env's public tank: its adapted bounds and both parts
        assert s["level"] == tank.params.e_up and s["flow_limit"] == tank.params.edot_low
        assert s["working"] == tank.energy and s["reserve"] == tank.reserve
        assert s["energy"] == pytest.approx(s["working"] + s["reserve"])
        assert 0.0 <= s["contact"] <= 1.0 and s["decisions"] == k + 2
        levels.append(s["level"])
        flows.append(s["flow_limit"])
    core.hold()  # a hold does not adapt: no new decision
    assert core.tank_summary()["decisions"] == 13
    assert s["level_range"] == [min(levels), max(levels)]
    assert s["flow_limit_range"] == [min(flows), max(flows)]
    assert 0.2 <= min(levels) <= max(levels) <= 6.0 and -0.5 <= min(flows) <= max(flows) <= -0.25
    assert s["energy"] < 6.0  # the actions drew on the outer budget


def test_core_of_a_fixed_tank_reports_only_its_bounds():
    core = ControlCore("eb6-ef5", layer=True)
    s = core.tank_summary()
    assert set(s) == FIXED_KEYS
    assert s == {"energy": 6.0, "e_up": 6.0, "edot_low": -0.5}


@pytest.mark.slow
@pytest.mark.parametrize("config", ["ad6-ef5", "eb6-ef5"])
def test_control_summary_and_recording(config, tmp_path, deploy_key):
    port = free_port()
    handler = signal.getsignal(signal.SIGINT)
    rrd = tmp_path / "e.rrd"
    s = control(
        ControlSettings(
            config=config,
            layer=True,
            episodes=1,
            max_episode_s=0.2,
            endpoint=f"tcp/127.0.0.1:{port}",
            rerun=f"save:{rrd}",
            duration=60,
            key=str(deploy_key),
        )
    )
    assert signal.getsignal(signal.SIGINT) is handler
    assert s["exit"] == "episodes" and s["ticks"] == 200
    tank = s["tank"]
    assert tank["e_up"] == 6.0 and tank["edot_low"] == -0.5
    rows = read_entities(rrd)
    for name in SCALARS:
        assert rows[f"/{name}"] == 200, rows
    _, e_up = read_scalars(rrd, "tank/energy_up")
    assert set(e_up) == {6.0}  # the outer budget, adaptive or not
    if config.startswith("ad"):
        # No action came: the tank holds the reset's free-space bounds throughout.
        assert tank["level"] == pytest.approx(0.2) and tank["flow_limit"] == -0.25
        assert tank["decisions"] == 1 and tank["level_range"] == [tank["level"]] * 2
        for name in ADAPTIVE_SCALARS:
            assert rows[f"/{name}"] == 200, rows
        _, level = read_scalars(rrd, "tank/level")
        _, flow = read_scalars(rrd, "tank/flow_limit_adapted")
        _, budget = read_scalars(rrd, "tank/budget")
        _, energy = read_scalars(rrd, "tank/energy")
        assert set(level) == {tank["level"]} and set(flow) == {-0.25}
        assert np.all(energy <= level + 1e-12) and np.all(budget >= energy - 1e-12)
        assert budget[-1] == pytest.approx(tank["energy"])
    else:
        assert set(tank) == FIXED_KEYS  # a fixed tank: only the added bounds
        for name in ADAPTIVE_SCALARS:
            assert f"/{name}" not in rows
        assert "/tank/level" not in read_entities(rrd, static=True)


def test_recorder_plots_the_adapted_bounds_as_their_own_series(tmp_path):
    path = tmp_path / "ad.rrd"
    rec = EnergyRecorder(path, flow_limit=-0.7, force_limit=40.0, e_up=8.0, chunk=7, adaptive=True)
    for t in range(1, 31):
        level = 0.02 if t <= 15 else 8.0
        rec.record(t, 0.01, -0.1, 1.0, 300.0, 300.0, 1.0, np.array([0.4, 0.0]), level, -0.35, 7.9)
        rec.pump()
    rec.close()
    rows = read_entities(path)
    for name in SCALARS + ADAPTIVE_SCALARS:
        assert rows[f"/{name}"] == 30, rows
    ticks, level = read_scalars(path, "tank/level")
    np.testing.assert_array_equal(ticks, np.arange(1, 31))
    np.testing.assert_array_equal(level, np.where(ticks <= 15, 0.02, 8.0))
    assert set(read_scalars(path, "tank/flow_limit_adapted")[1]) == {-0.35}
    assert set(read_scalars(path, "tank/flow_limit")[1]) == {-0.7}  # the outer bound
    assert set(read_scalars(path, "tank/budget")[1]) == {7.9}
    static = read_entities(path, static=True)
    assert all(static[f"/{name}"] == 1 for name in ADAPTIVE_SCALARS)  # their styles
    # One more plot than a fixed tank's recording (the budget left).
    fixed = tmp_path / "eb.rrd"
    EnergyRecorder(fixed, flow_limit=-0.7, force_limit=40.0).close()
    views = [sum(k.startswith("/view/") for k in read_blueprint(p)) for p in (fixed, path)]
    assert views[1] > views[0]


def test_training_trace_adds_the_adapted_level_and_flow_limit(tmp_path):
    from deploy.recording import RerunSink
    from training.recording import TrainingRecorder

    path = tmp_path / "training.rrd"
    rec = TrainingRecorder(RerunSink("save", path=path), e_up=8.0, e_low=0.0)
    n = 250
    energy = np.full(n, 0.015)
    power = np.full(n, 0.1)
    level = np.r_[np.full(100, 0.02), np.full(150, 8.0)]
    flow = np.r_[np.full(100, -0.35), np.full(150, -0.7)]
    rec.trace(1, energy, power, tank_level=level, tank_flow_limit=flow)
    rec.trace(2, energy, power)  # a fixed tank's trace: as before
    rec.close()
    rows = read_entities(path)
    assert rows["/energy/ep00001/level"] == n and rows["/energy/ep00001/flow_limit"] == n
    assert rows["/energy/ep00001/tank"] == n and rows["/energy/ep00002/tank"] == n
    assert "/energy/ep00002/level" not in rows and "/energy/ep00002/flow_limit" not in rows
    ticks, got = read_scalars(path, "energy/ep00001/level")
    np.testing.assert_array_equal(ticks, np.arange(n))
    np.testing.assert_array_equal(got, level)
    np.testing.assert_array_equal(read_scalars(path, "energy/ep00001/flow_limit")[1], flow)

"""Setpoint semantics of the env: measured tip + dp, or the integrated setpoint with bounded
wind-up."""

from __future__ import annotations

import numpy as np
import pytest

from maze.env import DP_MAX, K_MAX, WINDUP_MAX, PassiveMazeEnv


def _tip(env: PassiveMazeEnv) -> np.ndarray:
    return env.data.site_xpos[env.scene.tip_site].copy()


def test_measured_setpoint_is_the_tip_plus_dp():
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    env.step([DP_MAX, 0.0, K_MAX, K_MAX])
    tip = _tip(env)
    env.command([0.01, -0.005, K_MAX, K_MAX])
    np.testing.assert_allclose(env.setpoint[:2], tip[:2] + np.array([0.01, -0.005]))
    assert env.setpoint[2] == pytest.approx(env.layout.tip_z)


def test_integrated_setpoint_adds_dp_to_the_previous_setpoint():
    env = PassiveMazeEnv(setpoint="integrated", native_loop=False)
    env.reset(seed=0)
    start = env.setpoint.copy()
    env.command([0.01, 0.0, K_MAX, K_MAX])
    env.command([0.01, 0.0, K_MAX, K_MAX])  # no ticks in between: the tip has not moved
    np.testing.assert_allclose(env.setpoint[:2], start[:2] + np.array([0.02, 0.0]), atol=1e-12)


def test_integrated_setpoint_lead_is_bounded_by_the_windup():
    env = PassiveMazeEnv(setpoint="integrated", windup=0.04, native_loop=False)
    env.reset(seed=0)
    tip = _tip(env)
    for _ in range(5):
        env.command([DP_MAX, DP_MAX, K_MAX, K_MAX])
    lead = env.setpoint[:2] - tip[:2]
    assert np.hypot(*lead) == pytest.approx(0.04)
    np.testing.assert_allclose(lead[0], lead[1])  # the direction is kept


def test_integrated_pushing_into_a_wall_builds_the_force_up():
    """Pushed on into a wall, the integrated setpoint presses harder from step to step, up to
    about k * windup; the measured one stays at about k * dp."""
    forces = {}
    for kind in ("measured", "integrated"):
        env = PassiveMazeEnv("agnostic", setpoint=kind)
        env.reset(seed=0)
        f = []
        for _ in range(25):  # -y runs into the start lane's wall
            obs, _, term, _, _ = env.step([0.0, -0.01, 600.0, 600.0])
            f.append(float(np.linalg.norm(obs[:3])))
            if term:
                break
        forces[kind] = max(f)
    assert forces["measured"] < 0.01 * 600 * 1.5
    assert forces["integrated"] > 2 * forces["measured"]
    assert forces["integrated"] < WINDUP_MAX * 600 * 1.2


def test_bad_setpoint_options_are_refused():
    with pytest.raises(ValueError, match="setpoint"):
        PassiveMazeEnv(setpoint="absolute")
    with pytest.raises(ValueError, match="windup"):
        PassiveMazeEnv(setpoint="integrated", windup=0.0)

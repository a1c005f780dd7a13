"""The F/T sensor reads the external wrench with the tool's weight and inertia removed."""

import mujoco
import numpy as np
import pytest

from maze.env import PassiveMazeEnv


def _contact_force_on_tool(env):
    m, d = env.model, env.data
    stick = m.geom("tool_stick").id
    total = np.zeros(3)
    f = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if stick in (c.geom[0], c.geom[1]):
            mujoco.mj_contactForce(m, d, i, f)
            fw = c.frame.reshape(3, 3).T @ f[:3]  # force on geom[1] from geom[0]
            total += fw if c.geom[1] == stick else -fw
    return total


def test_free_space_reads_zero_while_moving():
    env = PassiveMazeEnv()
    env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.03, 0.0, 1000, 1000]))
        assert np.abs(obs[:3]).max() < 0.05  # weight (1.5 N) and inertia removed


def test_steady_push_against_wall_reads_that_force():
    env = PassiveMazeEnv("agnostic")
    lay = env.layout
    env.reset(seed=0, options={"start": np.array([*lay.to_world([-0.05, -0.11]), lay.tip_z])})
    k, dp = 500.0, 0.02
    for _ in range(25):  # settle against the south wall
        obs, *_ = env.step(np.array([0.0, -dp, k, k]))
    truth = _contact_force_on_tool(env)
    # Steady state: the spring pushes k*dp into the wall; the wall pushes back as much.
    assert obs[1] == pytest.approx(k * dp, rel=0.05)
    assert obs[1] == pytest.approx(truth[1], rel=0.05)
    np.testing.assert_allclose(obs[:3], truth, atol=0.05 * k * dp)


def test_applied_external_force_is_read():
    env = PassiveMazeEnv("agnostic", ticks_per_step=200)
    env.reset(seed=0)
    applied = np.array([6.0, -4.0, 3.0])
    env.data.xfrc_applied[env.scene.tool_body, :3] = applied
    for _ in range(6):
        obs, *_ = env.step(np.array([0.0, 0.0, 600, 600]))
    np.testing.assert_allclose(obs[:3], applied, rtol=0.05, atol=0.05)

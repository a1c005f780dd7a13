"""``PassivePegInHole-v0``: the second task on the same arm, controller, tank and layer. Its
spaces, the scene's hole and chamfer, the scripted spiral search that inserts, the reward and
constraints in the paper's form, and the workspace box (its passivity guarantee:
tests/maze/test_passivity_guarantee.py, with the maze's)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import maze
from maze.peg import PassivePegInHoleEnv, PegLayout, SpiralInsert
from maze.tasks import task

TOL = 2e-3  # J: integration tolerance of the net work


def test_registered_and_passes_the_env_checker():
    env = gym.make(maze.PEG_ENV_ID)
    assert isinstance(env.unwrapped, PassivePegInHoleEnv)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (4,) and env.observation_space.shape == (9,)
    np.testing.assert_allclose(env.action_space.low, [-0.01, -0.01, -0.01, 300])
    np.testing.assert_allclose(env.action_space.high, [0.01, 0.01, 0.01, 1000])
    assert task("peg-in-hole").env_id == maze.PEG_ENV_ID
    with pytest.raises(ValueError, match="--task='cube' is not one of maze, peg-in-hole"):
        task("cube")


def test_reset_starts_above_the_block_within_the_offset():
    env = PassivePegInHoleEnv()
    lay = env.layout
    laterals = []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        assert info["depth"] == pytest.approx(-lay.start_height, abs=1e-4)  # 10 mm above
        assert info["lateral"] <= lay.start_offset + 1e-4
        np.testing.assert_allclose(obs[6:], info["tool_pos"])
        laterals.append(info["lateral"])
    assert max(laterals) > 0.01 and min(laterals) < 0.008  # spread over the disk


def test_bad_actions_name_the_value_and_change_nothing():
    env = PassivePegInHoleEnv()
    env.reset(seed=0)
    before = env.setpoint.copy()
    with pytest.raises(ValueError, match=r"expected \(4,\) = \(dp_x \[m\], dp_y \[m\], dp_z"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="contains NaN or inf; allowed: dp_x, dp_y, dp_z in"):
        env.step(np.array([0.0, np.nan, 0.0, 500.0]))
    np.testing.assert_array_equal(env.setpoint, before)
    # Out of bounds but finite: clipped (a 5 cm step is 1 cm, 5000 N/m is 1000).
    g = env.command(np.array([0.05, 0.0, 0.0, 5000.0]))
    assert g.k_action == (1000.0, 1000.0, 1000.0)
    tip = env.data.site_xpos[env.scene.tip_site]
    assert env.setpoint[0] - tip[0] == pytest.approx(0.01)


def test_the_hole_admits_the_peg_and_the_block_stops_it_elsewhere():
    """Pressed straight down on the hole's axis the peg goes in and succeeds; 25 mm off the
    axis it rests on the block's top."""
    lay = PegLayout()
    env = PassivePegInHoleEnv(max_steps=40)
    z = lay.top_z + lay.start_height + lay.peg_radius
    for dx, inserted in ((0.0, True), (0.025, False)):
        env.reset(seed=0, options={"start": np.array([lay.center[0] + dx, lay.center[1], z])})
        for _ in range(40):
            *_, terminated, truncated, info = env.step(np.array([0.0, 0.0, -0.008, 800.0]))
            if terminated or truncated:
                break
        assert info["success"] is inserted
        if not inserted:
            assert abs(info["depth"]) < 1e-3  # on the top, not through it
            assert info["wrench"][2] > 2.0  # the block pushes back up


def test_chamfer_guides_a_peg_that_lands_on_the_rim():
    """An axis 9 mm off (the peg's side lands on the 2 mm chamfer, 0.5 mm inside the rim):
    pressing down with a compliant setpoint the chamfer pushes the peg to the axis and in."""
    lay = PegLayout()
    env = PassivePegInHoleEnv(max_steps=60)
    z = lay.top_z + lay.start_height + lay.peg_radius
    env.reset(seed=0, options={"start": np.array([lay.center[0] + 0.009, lay.center[1], z])})
    for _ in range(60):
        *_, terminated, truncated, info = env.step(np.array([0.0, 0.0, -0.006, 300.0]))
        if terminated or truncated:
            break
    assert info["success"]


def test_spiral_search_inserts_at_deployment_settings():
    """The scripted policy finds the hole by touch and inserts in every one of 12 episodes
    behind the passivity layer (E_up 6 J, -0.5 W), without a violation."""
    env = gym.make(maze.PEG_ENV_ID, config="eb6-ef5", tank_mode="filter")
    policy = task("peg-in-hole").scripted(env.unwrapped)
    assert isinstance(policy, SpiralInsert)
    successes, steps, searched = 0, [], 0
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        phases, n = set(), 0
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            phases.add(policy.phase)
            n += 1
            assert not any(info["violations"].values())
            if terminated or truncated:
                break
        successes += info["success"]
        steps.append(n)
        searched += "search" in phases
    assert successes == 12
    assert max(steps) < 100  # well inside the time limit
    assert searched >= 6  # most starts miss the hole: the spiral found it


def test_reward_in_the_papers_form():
    env = PassivePegInHoleEnv(reward="distance")
    env.reset(seed=1)
    _, r, *_, info = env.step(np.array([0.0, 0.0, 0.0, 300.0]))
    assert r == pytest.approx(-400.0 * info["distance"], rel=1e-6)
    assert info["reward_distance"] == pytest.approx(r) and info["reward_goal"] == 0.0
    progress = PassivePegInHoleEnv(reward="progress")
    _, info0 = progress.reset(seed=1)
    _, r, *_, info = progress.step(np.array([0.0, 0.0, -0.005, 600.0]))
    assert r == pytest.approx(400.0 * (info0["distance"] - info["distance"]), rel=1e-6)


def test_the_setpoint_stays_in_the_workspace_over_the_hole():
    env = PassivePegInHoleEnv()
    lay = env.layout
    env.reset(seed=0)
    for _ in range(30):  # up and sideways as far as the actions go
        env.step(np.array([0.01, -0.01, 0.01, 1000.0]))
    x = env.setpoint
    assert x[0] == pytest.approx(lay.center[0] + lay.workspace_half)
    assert x[1] == pytest.approx(lay.center[1] - lay.workspace_half)
    assert x[2] == pytest.approx(lay.top_z + lay.peg_radius + lay.workspace_height)
    tip = env.data.site_xpos[env.scene.tip_site]
    assert np.all(np.abs(tip - x) < 0.005)  # and the tip followed it there

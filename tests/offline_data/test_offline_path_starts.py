"""Offline episodes that start along the corridor (``path_starts``), and task records whose
reward is recomputed in a run's form (real MuJoCo, in process)."""

from __future__ import annotations

import numpy as np
import pytest

from maze.scene import MazeLayout
from offline_data.behaviour import path_start
from offline_data.collect import WorkerStream, collect, collect_arrays
from offline_data.dataset import load, task_records
from services.cli import main


@pytest.fixture(scope="module")
def spread(tmp_path_factory):
    """600 transitions, every episode started along the corridor."""
    path = tmp_path_factory.mktemp("spread") / "data"
    collect(600, path, workers=1, seed=3, progress=False, in_process=True, path_starts=1.0)
    return load(path)


def _episode_starts(arrays):
    first = np.r_[True, arrays["episode"][1:] != arrays["episode"][:-1]]
    return arrays["obs"][first]


def test_path_starts_cover_the_turnaround_and_the_exit_lane(spread):
    lay = MazeLayout()
    starts = lay.to_maze(_episode_starts(spread.arrays)[:, 6:8])
    in_turn = starts[:, 0] > lay.divider_end
    in_exit_lane = (starts[:, 0] < lay.divider_end) & (starts[:, 1] > 0)
    assert in_turn.any() and in_exit_lane.any()
    # No start is a success already, and none begins pressed on a wall or a sphere.
    assert np.all(starts[:, 0] > lay.exit_x)
    assert np.abs(_episode_starts(spread.arrays)[:, :3]).max() < 1.0
    assert spread.block["collection"]["path_starts"] == 1.0
    # Each episode's start is stored (so it can be replayed), and the tip began there.
    first = np.r_[True, spread.arrays["episode"][1:] != spread.arrays["episode"][:-1]]
    asked = spread.arrays["episode_start"][first]
    assert not np.isnan(asked).any()
    # (The reset's IK lands within a few centimetres of a start far from the ready pose.)
    np.testing.assert_allclose(_episode_starts(spread.arrays)[:, 6:9], asked, atol=0.03)


def test_task_starts_stay_in_the_start_region_without_path_starts():
    arrays = collect_arrays(150, workers=1, seed=3, progress=False, in_process=True, path_starts=0)
    assert np.isnan(arrays["episode_start"]).all()
    x0, x1, y0, y1 = MazeLayout().start_box
    xy = MazeLayout().to_maze(_episode_starts(arrays)[:, 6:8])
    assert np.all((xy[:, 0] > x0 - 0.01) & (xy[:, 0] < x1 + 0.01))
    assert np.all((xy[:, 1] > y0 - 0.01) & (xy[:, 1] < y1 + 0.01))


def test_path_start_samples_lie_inside_the_lanes():
    lay, rng = MazeLayout(), np.random.default_rng(0)
    xy = np.array([lay.to_maze(path_start(lay, rng)) for _ in range(500)])
    inner = lay.wall / 2 + 0.008  # the centre wall's half thickness and the tool radius
    assert np.all(np.abs(xy[:, 0]) < lay.half_x) and np.all(np.abs(xy[:, 1]) < lay.half_y)
    beside_divider = xy[:, 0] < lay.divider_end
    assert np.all(np.abs(xy[beside_divider, 1]) > inner)


def test_path_starts_are_deterministic_and_leave_the_other_streams_alone():
    a = WorkerStream(0, 5, path_starts=0.5).collect(80)
    b = WorkerStream(0, 5, path_starts=0.5).collect(80)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])  # NaN (a start in the region) equals NaN
    # The episode seeds (and the policy's stream) do not depend on the share.
    c = WorkerStream(0, 5, path_starts=0.0).collect(80)
    seeds_a, seeds_c = (list(dict.fromkeys(x["episode_seed"])) for x in (a, c))
    n = min(len(seeds_a), len(seeds_c))
    assert n >= 2 and seeds_a[:n] == seeds_c[:n]


def test_the_cli_help_states_the_collector_default(capsys):
    from offline_data.collect import PATH_STARTS

    with pytest.raises(SystemExit):
        main(["offline", "collect", "--help"])
    assert f"(default: {PATH_STARTS:g})" in " ".join(capsys.readouterr().out.split())


def test_bad_path_starts_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"path_starts=1\.5"):
        collect_arrays(10, workers=1, in_process=True, path_starts=1.5)
    assert main(["offline", "collect", "--transitions", "10", "--out", str(tmp_path / "d"),
                 "--path-starts", "-0.1"]) == 2  # fmt: skip
    assert "--path-starts=-0.1" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_recomputed_distance_reward_is_the_stored_one(spread):
    data = spread.for_config("agnostic")
    rec = task_records(data, "distance")  # the collection env's own form
    np.testing.assert_allclose(rec["reward"], data["reward"], atol=1e-3)
    prog = task_records(data, "progress")
    assert np.all(prog["reward"][data["cost_force"]] < -200)  # the collision penalty
    assert np.abs(prog["reward"][~data["cost_force"] & ~data["success"]]).max() < 400 * 0.05
    assert set(rec) == {"obs", "action", "reward", "next_obs", "done"}
    assert np.abs(rec["action"]).max() <= 1.0
    with pytest.raises(ValueError, match="reward='shaped'"):
        task_records(data, "shaped")


def test_recomputed_reward_charges_the_energy_each_step_drew(spread):
    data = spread.for_config("eb4")
    plain = task_records(data, "progress")
    charged = task_records(data, "progress", energy_cost=25.0)
    drawn = np.maximum(-data["tank_net"], 0.0)
    assert drawn.max() > 0.05  # the behaviour policy moves the arm
    np.testing.assert_allclose(charged["reward"], plain["reward"] - 25.0 * drawn, atol=1e-4)


def test_recomputed_reward_charges_the_flow_cost_where_a_flow_limit_is_enforced(spread):
    from maze.config import ExperimentConfig
    from maze.reward import FLOW_COST_FROM

    plain = spread.task_records("eb8-ef7", "progress")
    charged = spread.task_records("eb8-ef7", "progress", flow_cost=40.0)
    data = spread.for_config("eb8-ef7")
    limit = -ExperimentConfig.parse("eb8-ef7").tank.edot_low
    ratio = np.maximum(-data["flow_min"], 0.0) / limit
    expected = -40.0 * np.maximum(ratio - FLOW_COST_FROM, 0.0) / (1.0 - FLOW_COST_FROM)
    assert (expected < 0).any()  # the behaviour policy drains past half the limit somewhere
    np.testing.assert_allclose(charged["reward"], plain["reward"] + expected, atol=1e-4)
    # No flow limit in eb8: nothing to pay.
    np.testing.assert_array_equal(
        spread.task_records("eb8", "progress", flow_cost=40.0)["reward"],
        spread.task_records("eb8", "progress")["reward"],
    )

"""Collection on real Ray actors driving the real MuJoCo maze: violations of every kind,
round trip, determinism, and the relabelled labels against the env run with that config."""

import numpy as np
import pytest
import ray

from maze.env import PassiveMazeEnv
from offline_data.collect import collect, collect_arrays, shares
from offline_data.dataset import COLUMNS, load
from services.cli import main

SEED, WORKERS, N = 3, 2, 1200


@pytest.fixture(scope="module")
def ray_local():
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False)
    yield
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def dataset(ray_local, tmp_path_factory):
    path = collect(
        N, tmp_path_factory.mktemp("col") / "ds", workers=WORKERS, seed=SEED, progress=False
    )
    return load(path)


def test_collected_data_has_every_kind_of_violation(dataset):
    assert len(dataset) == N
    assert dataset.obs.shape == (N, 9) and dataset.action.shape == (N, 4)
    assert dataset.arrays["worker"].tolist() == sorted(dataset.arrays["worker"].tolist())
    assert np.bincount(dataset.arrays["worker"]).tolist() == shares(N, WORKERS)
    force, tank, flow = (int(dataset.arrays[f"cost_{k}"].sum()) for k in ("force", "tank", "flow"))
    assert force >= 10 and tank >= 1 and flow >= 10
    # Force violations end the (agnostic) episodes: the share the behaviour policy is tuned for.
    assert 0.015 < force / N < 0.07
    np.testing.assert_array_equal(dataset.terminal, dataset.cost_force | dataset.arrays["success"])
    # A worker's last episode is cut at its share unless it happened to end right there.
    worker_last = np.flatnonzero(np.diff(dataset.arrays["worker"], append=-1))
    assert set(np.flatnonzero(dataset.arrays["cut"])) <= set(worker_last)
    assert np.all(dataset.truncated[dataset.arrays["cut"]])
    # Budget violations at a smaller budget exist too (what the eb<B> runs pre-train on).
    assert dataset.violations_for("eb4")["tank"].any()
    rc = dataset.block["relabel_check"]
    assert rc["budget_label_mismatches"] == 0 and rc["flow_label_mismatches"] == 0
    assert rc["tank_energy_max_abs_error"] < 1e-9


@pytest.mark.slow
def test_same_seed_and_workers_give_identical_arrays(dataset, ray_local):
    again = collect_arrays(N, workers=WORKERS, seed=SEED, progress=False)
    assert set(again) == set(COLUMNS)
    for name in COLUMNS:  # also the round trip: what was loaded equals what was collected
        np.testing.assert_array_equal(dataset.arrays[name], again[name], err_msg=name)
    other = collect_arrays(100, workers=WORKERS, seed=SEED + 1, progress=False)
    assert not np.array_equal(other["obs"], again["obs"][:100])


def test_agnostic_labels_use_force_only(dataset):
    cost, valid = dataset.labels_for("agnostic")
    np.testing.assert_array_equal(cost, dataset.cost_force)
    assert valid.all()
    assert (dataset.cost_tank & ~cost).any() and (dataset.cost_flow & ~cost).any()


def test_flow_labels_follow_the_flow_limit(dataset):
    flow_min = dataset.arrays["flow_min"]
    v5 = dataset.violations_for("eb6-ef5")
    np.testing.assert_array_equal(v5["flow"], flow_min < -0.5)
    np.testing.assert_array_equal(v5["flow"], dataset.cost_flow)  # the env's own flag
    np.testing.assert_array_equal(v5["tank"], dataset.cost_tank)  # re-integrated at 6 J
    cost, valid = dataset.labels_for("eb8-ef7")
    v7 = flow_min < -0.7
    assert np.all(cost[v7]) and (v7 & valid).any()
    # -0.7 W is looser than -0.5 W: some -0.5 W violations are no cost at -0.7 W.
    assert (dataset.cost_flow & ~v7 & valid & ~cost).any()
    # And every valid cost of eb8-ef7 is explained by one of its constraints.
    v = dataset.violations_for("eb8-ef7")
    np.testing.assert_array_equal(cost, v["force"] | v["tank"] | v["flow"])


def _first_cost_episodes(dataset, config, kind):
    """Episodes whose first cost under ``config`` is a violation of ``kind`` (not force)."""
    cost, valid = dataset.labels_for(config)
    viol = dataset.violations_for(config)
    first = cost & valid & viol[kind] & ~viol["force"]
    return [(int(dataset.episode[t]), t) for t in np.flatnonzero(first)]


@pytest.mark.parametrize(("config", "kind"), [("eb4", "tank"), ("eb8-ef7", "flow")])
def test_relabelled_cost_matches_running_the_env_with_that_config(dataset, config, kind):
    cases = _first_cost_episodes(dataset, config, kind)
    assert cases, f"no episode of the test data ends on a {kind} cost under {config}"
    env = PassiveMazeEnv(config, tank_mode="monitor", max_steps=200)
    for episode, t_cost in cases[:3]:
        rows = np.flatnonzero(dataset.episode == episode)
        start = dataset.arrays["episode_start"][rows[0]]
        options = None if np.isnan(start).any() else {"start": start}
        obs, _ = env.reset(seed=int(dataset.arrays["episode_seed"][rows[0]]), options=options)
        np.testing.assert_array_equal(obs, dataset.obs[rows[0]])
        for t in rows:
            obs, _, terminated, _, info = env.step(dataset.action[t])
            if t < t_cost:
                assert not terminated and info["cost"] == 0.0
                np.testing.assert_array_equal(obs, dataset.next_obs[t])
            else:
                assert terminated and info["cost"] == 1.0 and info["violations"][kind]
                break
    env.close()


@pytest.mark.slow
def test_cli_collect_and_inspect(ray_local, tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "offline",
                "collect",
                "--transitions",
                "150",
                "--out",
                str(out),
                "--workers",
                "2",
                "--seed",
                "5",
                "--no-progress",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "transitions 150" in text and "force" in text and "eb8-ef7" in text
    assert main(["offline", "inspect", str(out), "--config", "eb6-ef5"]) == 0
    text = capsys.readouterr().out
    assert "transitions 150" in text and "eb6-ef5" in text and "tank" in text
    assert main(["offline", "collect", "--transitions", "10", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["offline", "inspect", str(tmp_path / "missing")]) == 2


def test_bad_arguments(ray_local, tmp_path):
    with pytest.raises(ValueError, match="workers=8 needs 8 CPUs"):
        collect_arrays(10, workers=8, progress=False)
    with pytest.raises(ValueError, match="transitions"):
        collect_arrays(0, workers=1, progress=False)

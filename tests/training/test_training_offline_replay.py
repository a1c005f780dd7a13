"""``--offline-replay``: offline data kept in the online replays after pre-training (in
process, real MuJoCo and torch)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maze.config import ExperimentConfig
from offline_data.collect import collect
from offline_data.dataset import load
from training import TrainConfig, train


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("offline") / "data"
    collect(400, path, workers=1, seed=1, progress=False, in_process=True, path_starts=0.5)
    return path


def _replay_rows(run, name):
    z = np.load(run / "checkpoint" / f"{name}.npz")
    return int(z["size"]), z


@pytest.mark.parametrize(
    "keep, task_extra, risk_extra",
    [("none", 0, 0), ("auto", 400, 400), ("task", 400, 0), ("risk", 0, 400)],
)
@pytest.mark.slow
def test_offline_records_stay_in_the_replays(data, tmp_path, keep, task_extra, risk_extra):
    out = tmp_path / "run"
    cfg = TrainConfig(
        ray=False, env_steps=60, warmup=30, random_warmup=30, max_steps=30,
        pretrain_data=str(data), pretrain_updates=5, offline_replay=keep,
        progress=False, out=str(out), rerun="none", eval_every=0,
    )  # fmt: skip
    result = train(cfg)
    assert result.env_steps == 60  # offline rows are not env steps
    task_n, task = _replay_rows(out, "task_replay")
    risk_n, _ = _replay_rows(out, "risk_replay")
    assert (task_n, risk_n) == (60 + task_extra, 60 + risk_extra)
    if task_extra:
        # The offline rows come first, with the run's (progress) reward recomputed.
        expected = load(data).task_records("agnostic", "progress")["reward"]
        np.testing.assert_allclose(task["reward"][:400], expected, rtol=1e-6)
        resumed = train(cfg.replace(resume=str(out), env_steps=90, pretrain_data=None))
        assert resumed.env_steps == 90
        assert _replay_rows(out, "task_replay")[0] == 90 + task_extra


def test_offline_replay_needs_offline_data():
    # auto (the default): both with offline data, nothing without.
    assert TrainConfig().offline_kept == "both"
    assert TrainConfig(learner="sac").validate().offline_kept == "none"
    assert TrainConfig(pretrain_data="none").validate().offline_kept == "none"
    with pytest.raises(ValueError, match="--offline-replay=both"):
        TrainConfig(offline_replay="both", pretrain_data="none").validate()
    with pytest.raises(ValueError, match="--offline-replay=task"):
        TrainConfig(offline_replay="task", learner="sac").validate()
    with pytest.raises(ValueError, match="--offline-replay='all'"):
        TrainConfig(offline_replay="all").validate()


@pytest.mark.slow
def test_plain_sac_with_offline_data_seeds_its_task_replay(data, tmp_path):
    out = tmp_path / "sac"
    cfg = TrainConfig(
        learner="sac", ray=False, env_steps=60, warmup=30, random_warmup=30, max_steps=30,
        pretrain_data=str(data), progress=False, out=str(out), rerun="none", eval_every=0,
    )  # fmt: skip
    assert cfg.validate().offline_kept == "task"  # auto: plain SAC has no risk replay
    result = train(cfg)
    assert result.env_steps == 60
    task_n, task = _replay_rows(out, "task_replay")
    assert task_n == 60 + 400
    expected = load(data).task_records("agnostic", "progress")["reward"]
    np.testing.assert_allclose(task["reward"][:400], expected, rtol=1e-6)
    meta = json.loads((out / "checkpoint" / "meta.json").read_text())
    pretrain = meta["extra"]["run"]["pretrain"]
    assert (pretrain["updates"], pretrain["kept_in_replay"], pretrain["risk_loss"]) == (
        0,
        "task",
        None,
    )
    with pytest.raises(ValueError, match="no risk replay"):
        cfg.replace(offline_replay="both").validate()


@pytest.mark.slow
def test_sac_lagrangian_with_offline_data_seeds_its_task_and_cost_replays(data, tmp_path):
    out = tmp_path / "sac-lag"
    cfg = TrainConfig(
        learner="sac-lag", config="eb8", ray=False, env_steps=60, warmup=30, random_warmup=30,
        max_steps=30, pretrain_data=str(data), progress=False, out=str(out), rerun="none",
        eval_every=0,
    )  # fmt: skip
    assert cfg.validate().offline_kept == "both"  # its cost replay takes the costs
    dataset = load(data)
    # Labelled as the training env ends its episodes: at the budget less its margin.
    eb8 = ExperimentConfig.parse("eb8").with_budget_margin(cfg.budget_margin)
    costs = dataset.cost_records(eb8, ("force", "tank"))
    n = len(costs["cost"])
    assert costs["cost"].shape == (n, 2) and costs["cost"].any()
    # A column per constraint: the force column is the force-only risk cost, and a row costs
    # where any enforced constraint is violated.
    np.testing.assert_array_equal(costs["cost"][:, 0], dataset.risk_records(eb8, "force")["cost"])
    np.testing.assert_array_equal(costs["cost"].any(axis=1), dataset.risk_records(eb8)["cost"] > 0)
    result = train(cfg)
    assert result.env_steps == 60
    task_n, _ = _replay_rows(out, "task_replay")
    cost_n, cost = _replay_rows(out, "risk_replay")
    assert (task_n, cost_n) == (60 + n, 60 + n)
    np.testing.assert_array_equal(cost["cost"][:n], costs["cost"])
    meta = json.loads((out / "checkpoint" / "meta.json").read_text())
    assert meta["config"]["constraints"] == ["force", "tank"]
    pretrain = meta["extra"]["run"]["pretrain"]
    assert (pretrain["updates"], pretrain["kept_in_replay"]) == (0, "both")  # no pre-training
    with pytest.raises(ValueError, match="constraints=\\['wall'\\]"):
        dataset.cost_records("eb8", ("wall",))

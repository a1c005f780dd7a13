"""Offline data of the peg-in-hole task: its behaviour policy, the dataset's task, the records
normalised in the peg's bounds with its reward recomputed, and a peg run pre-trained on them
(a maze dataset is refused for it)."""

import json

import numpy as np
import pytest

from offline_data.collect import collect
from offline_data.dataset import load
from training import TrainConfig, train


@pytest.fixture(scope="module")
def peg_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("peg") / "data"
    collect(600, path, workers=1, seed=2, progress=False, in_process=True, task="peg-in-hole")
    return path


def test_the_peg_data_hold_insertions_and_violations(peg_data):
    ds = load(peg_data)
    assert ds.task == "peg-in-hole" and ds.block["collection"]["path_starts"] == 0.0
    a = ds.arrays
    assert a["success"].sum() >= 3  # the noisy spiral inserts
    assert a["cost_force"].sum() >= 1 and a["cost_flow"].sum() >= 10
    assert set(np.unique(a["behaviour_mode"])) <= {0, 1, 2, 3}
    assert np.all(np.abs(a["action"][:, :3]) <= 0.01 + 1e-6)  # the peg's 1 cm bound
    risk = ds.risk_records("agnostic")
    assert np.all(np.abs(risk["action"]) <= 1.0 + 1e-6) and risk["action"][:, :3].min() < -0.9
    # The collection env paid the distance form: recomputed, the same rewards.
    task = ds.task_records("agnostic", "distance")
    data = ds.for_config("agnostic")
    np.testing.assert_allclose(task["reward"], data["reward"], rtol=1e-5, atol=1e-4)


@pytest.mark.slow
def test_a_peg_run_pretrains_on_peg_data_and_refuses_maze_data(peg_data, tmp_path):
    cfg = TrainConfig(
        task="peg-in-hole", ray=False, env_steps=60, warmup=30, random_warmup=30, max_steps=30,
        pretrain_data=str(peg_data), pretrain_updates=5, progress=False,
        out=str(tmp_path / "run"), rerun="none", eval_every=0,
    )  # fmt: skip
    assert TrainConfig(task="peg-in-hole").pretrain_source == "auto"
    result = train(cfg)
    assert result.env_steps == 60
    meta = json.loads((tmp_path / "run" / "checkpoint" / "meta.json").read_text())
    assert meta["extra"]["env"]["env_id"] == "PassivePegInHole-v0"
    assert meta["extra"]["env"]["action_high"][:3] == pytest.approx([0.01] * 3)
    maze = tmp_path / "maze"
    collect(50, maze, workers=1, seed=0, progress=False, in_process=True)
    with pytest.raises(ValueError, match="collected on the maze task, the run trains --task peg"):
        train(cfg.replace(pretrain_data=str(maze), out=str(tmp_path / "run2")))


def test_pretraining_alone_on_peg_data_takes_the_peg_s_scales(peg_data, tmp_path):
    from learner import load_checkpoint
    from training.pretrain import pretrain

    pretrain(str(peg_data), "agnostic", str(tmp_path / "ckpt"), updates=5, batch_size=32,
             progress=False)  # fmt: skip
    agent, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta["extra"]["spaces"]["env_id"] == "PassivePegInHole-v0"
    assert agent.config.obs_scale[6] == pytest.approx(0.02)  # the peg's 2 cm, not the maze's

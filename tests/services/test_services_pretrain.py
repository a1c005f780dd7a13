"""``passive-rl pretrain`` on a small dataset from the real maze: checkpoint, AUC, errors."""

import json

import numpy as np
import pytest

from actors.agents import maze_agent_config
from learner import load_checkpoint
from offline_data.behaviour import DEFAULT_PARAMS
from offline_data.collect import WorkerStream, assemble
from offline_data.dataset import save
from services.cli import main
from training.pretrain import roc_auc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    stream = WorkerStream(0, seed=5)
    table = assemble([[stream.collect(300), stream.collect(300)]])
    return save(
        table,
        tmp_path_factory.mktemp("ds") / "data",
        collection={"seed": 5, "workers": 1, "fragment": 300},
        behaviour=DEFAULT_PARAMS,
    )


def test_pretrain_writes_a_loadable_checkpoint(dataset, tmp_path, capsys):
    out = tmp_path / "ckpt"
    rc = main(
        [
            "pretrain",
            "--data",
            str(dataset),
            "--config",
            "eb8",
            "--out",
            str(out),
            "--updates",
            "150",
            "--batch-size",
            "64",
            "--holdout",
            "0.3",
            "--no-progress",
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["config"] == "eb8" and res["updates"] == 150 and res["violations"] > 0
    # The default risk state is train's: wrench and position.
    agent, meta = load_checkpoint(out, expected_config=maze_agent_config())
    assert agent.risk_updates == 150
    assert meta["extra"]["experiment"]["name"] == "eb8"
    assert meta["extra"]["pretrain"]["transitions"] == res["transitions"]
    assert 0 <= res["recovery_share_random_free"] <= 1
    assert 0 <= res["risk_random_free_mean"] <= 1


def test_pretrain_options_reach_the_critic(dataset, tmp_path, capsys):
    out = tmp_path / "ckpt"
    rc = main(
        [
            "pretrain",
            "--data",
            str(dataset),
            "--out",
            str(out),
            "--updates",
            "20",
            "--risk-state",
            "wrench",
            "--violation-fraction",
            "0",
            "--no-progress",
        ]
    )
    assert rc == 0
    agent, _ = load_checkpoint(out)
    assert agent.config.violation_fraction == 0.0 and len(agent.config.risk_obs_idx) == 6
    assert (
        main(
            [
                "pretrain",
                "--data",
                str(dataset),
                "--out",
                str(tmp_path / "z"),
                "--violation-fraction",
                "1",
            ]
        )
        == 2
    )
    assert "--violation-fraction=1.0" in capsys.readouterr().err


def test_pretrain_bad_input(dataset, tmp_path, capsys):
    assert (
        main(["pretrain", "--data", str(dataset), "--config", "eb0", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "eb0" in capsys.readouterr().err
    assert main(["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "y")]) == 2
    assert not (tmp_path / "y").exists()


def test_roc_auc():
    assert roc_auc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1])) == 1.0
    assert roc_auc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([0, 0, 1, 1])) == 0.0
    assert roc_auc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5
    with pytest.raises(ValueError, match="both classes"):
        roc_auc(np.array([0.5]), np.array([1]))


def test_adaptive_config_is_refused_with_the_served_configs(dataset, tmp_path, capsys):
    # pretrain: the labels of a self-adaptive tank cannot be derived; nothing is written.
    out = tmp_path / "ckpt"
    argv = ["pretrain", "--data", str(dataset), "--config", "ad8", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("passive-rl pretrain: error: config 'ad8' has a self-adaptive")
    assert "eb<B> and eb<B>-ef<F>" in err and "--pretrain-data none" in err
    assert not out.exists()
    # train with that data: refused while the run is prepared, before Ray, torch or a rollout.
    run = tmp_path / "run"
    argv = ["train", "--config", "ad8-ef7", "--pretrain-data", str(dataset), "--out", str(run)]
    assert main([*argv, "--no-ray"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("passive-rl train: error: config 'ad8-ef7' has a self-adaptive")
    assert "the fixed twin 'eb8-ef7' would give wrong labels" in err
    assert not (run / "checkpoint").exists() and not (run / "metrics.jsonl").exists()

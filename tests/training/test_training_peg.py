"""Training and evaluating on the peg-in-hole task (``--task peg-in-hole``): the run records
its task, the rollout and evaluation actors build the peg's env, and the checks name what the
task does not support (offline data: tests/offline_data/test_offline_peg.py)."""

import json

import numpy as np
import pytest

from actors.evaluation import EvaluationActor
from training import TrainConfig, train


@pytest.mark.slow
def test_a_peg_run_trains_records_its_task_and_evaluates_on_the_peg(tmp_path):
    out = tmp_path / "peg"
    cfg = TrainConfig(
        task="peg-in-hole", config="eb4", ray=False, env_steps=120, warmup=60,
        random_warmup=60, max_steps=40, progress=False, out=str(out), rerun="none",
        eval_every=0, pretrain_data="none",
    )  # fmt: skip
    result = train(cfg)
    assert result.env_steps == 120 and result.summary().startswith("train peg-in-hole eb4 seed 0")
    meta = json.loads((out / "checkpoint" / "meta.json").read_text())
    run = meta["extra"]["run"]
    assert run["task"] == "peg-in-hole" and run["env_config"] == "eb4"
    # The agent normalises the tip by the hole's position and 2 cm.
    assert meta["config"]["obs_offset"][6] == pytest.approx(0.5)
    assert meta["config"]["obs_scale"][6] == pytest.approx(0.02)
    # The evaluation builds the peg's env for this checkpoint (from its metadata).
    actor = EvaluationActor()
    records = actor.evaluate(str(out / "checkpoint"), "eb4", "monitor", seeds=[0, 1], max_steps=5)
    assert len(records) == 2
    env = next(iter(actor._envs.values())).unwrapped
    assert type(env).__name__ == "PassivePegInHoleEnv"
    assert np.all(np.asarray(env.action_space.high[:3]) == np.float32(0.01))


def test_the_peg_task_refuses_what_it_does_not_have():
    with pytest.raises(ValueError, match="measured setpoint only"):
        TrainConfig(task="peg-in-hole", setpoint="integrated").validate()
    with pytest.raises(ValueError, match="--task='cube' is not one of"):
        TrainConfig(task="cube").validate()
    assert TrainConfig().task == "maze" and TrainConfig().pretrain_source == "auto"

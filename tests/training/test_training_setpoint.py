"""A run's setpoint semantics reach its actors, its checkpoint and its evaluation."""

from __future__ import annotations

import pytest

from learner import load_checkpoint
from training import TrainConfig, train


@pytest.mark.slow
def test_the_setpoint_is_recorded_and_kept_on_resume(tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(
        ray=False, env_steps=60, warmup=30, max_steps=20, pretrain_data="none",
        progress=False, out=str(out), rerun="none", setpoint="integrated", windup=0.05,
        random_warmup=20, eval_every=0,
    )  # fmt: skip
    result = train(cfg)
    _, meta = load_checkpoint(result.checkpoint)
    run = meta["extra"]["run"]
    assert (run["setpoint"], run["windup"]) == ("integrated", 0.05)
    # A resumed run keeps its own semantics, whatever is given again.
    resumed = train(cfg.replace(resume=str(out), env_steps=90, setpoint="measured"))
    _, meta = load_checkpoint(resumed.checkpoint)
    assert meta["extra"]["run"]["setpoint"] == "integrated"


@pytest.mark.slow
def test_the_tank_settings_are_recorded_and_kept_on_resume(tmp_path):
    """The energy cost (resolved from unset: 200 / 4 J), the budget margin and the risk cost
    are the run's: a resume trains on with them, whatever is given again."""
    out = tmp_path / "run"
    cfg = TrainConfig(
        config="eb4", ray=False, env_steps=60, warmup=30, max_steps=20, pretrain_data="none",
        progress=False, out=str(out), rerun="none", random_warmup=20, eval_every=0,
        budget_margin=0.2,
    )  # fmt: skip
    _, meta = load_checkpoint(train(cfg).checkpoint)
    run = meta["extra"]["run"]
    assert (run["energy_cost"], run["budget_margin"], run["risk_cost"]) == (50.0, 0.2, "force")
    again = cfg.replace(
        resume=str(out), env_steps=90, energy_cost=0.0, budget_margin=0.0, risk_cost="enforced"
    )
    _, meta = load_checkpoint(train(again).checkpoint)
    run = meta["extra"]["run"]
    assert (run["energy_cost"], run["budget_margin"], run["risk_cost"]) == (50.0, 0.2, "force")

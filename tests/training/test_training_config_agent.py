"""The learner's `AgentConfig` and the env settings a run builds from its `TrainConfig`, for
every learner and several configs, against the table in ``agent_configs.json`` (the values
the run built before it derived them from the shared fields).

An intended change of what a run trains with is a change of that table: regenerate it with
``python tests/training/test_training_config_agent.py`` and review the diff.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from training.config import TrainConfig

TABLE = Path(__file__).with_name("agent_configs.json")


def built(changes: dict[str, Any]) -> dict[str, Any]:
    """The agent config (as a dict) and the env settings of a fresh run of
    ``TrainConfig(**changes)``."""
    from maze.config import ExperimentConfig
    from training.driver import Driver
    from training.run import Plan, SeedRun
    from training.rundir import RunDir
    from training.session import RaySession

    cfg = TrainConfig(**changes)
    plan = Plan(cfg, ExperimentConfig.parse(cfg.config), RunDir("unused"), None, None, None, None)
    run = SeedRun(plan, RaySession(False, 1, 0), Driver, backend=None)
    agent = run.agent_config()
    return {"changes": changes, "agent_config": agent.to_dict(), "env": run.env}


def test_agent_config_and_env_settings_are_as_before():
    rows = json.loads(TABLE.read_text(encoding="utf-8"))
    assert {r["changes"].get("learner", "recovery-rl") for r in rows} == {
        "recovery-rl",
        "sac",
        "sac-lag",
    }
    for row in rows:
        now = json.loads(json.dumps(built(row["changes"])))  # tuples as lists, as stored
        assert now == row, row["changes"]


def test_the_fields_shared_by_name_are_the_ones_the_run_passes():
    """A new `TrainConfig` field named like an `AgentConfig` one reaches the agent (that is
    the rule); this names today's, so that such a change is seen here."""
    import dataclasses

    from learner import AgentConfig

    agent = {f.name for f in dataclasses.fields(AgentConfig)}
    shared = {f.name for f in dataclasses.fields(TrainConfig)} & agent
    assert shared == {
        "seed",
        "gamma",
        "eps_risk",
        "violation_fraction",
        "gamma_safe",
        "cost_limit",
        "lagrange_kp",
        "lagrange_ki",
        "lagrange_kd",
        "lagrange_window",
        "precision",
    }
    assert {f.name for f in TrainConfig.fields_in("sac_lag")} <= shared


if __name__ == "__main__":
    rows = [built(r["changes"]) for r in json.loads(TABLE.read_text(encoding="utf-8"))]
    TABLE.write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    sys.exit(0)

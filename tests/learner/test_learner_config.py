"""AgentConfig: paper defaults, validation messages, JSON round trip."""

from __future__ import annotations

import dataclasses
import json

import pytest

from learner import Agent, AgentConfig


def test_defaults_are_the_paper_values() -> None:
    cfg = AgentConfig()
    assert (cfg.obs_dim, cfg.act_dim) == (9, 4)
    assert cfg.task_obs_idx == tuple(range(9))
    assert cfg.risk_obs_idx == tuple(range(6))
    assert cfg.obs_offset == (0.0,) * 9 and cfg.obs_scale == (1.0,) * 9
    assert (cfg.hidden, cfg.lr, cfg.gamma, cfg.tau, cfg.batch_size) == (256, 3e-4, 0.9, 0.005, 256)
    assert cfg.autotune_alpha and cfg.alpha == 0.2 and cfg.target_entropy == -4.0
    assert (cfg.gamma_safe, cfg.tau_safe, cfg.eps_risk) == (0.85, 2e-4, 0.65)
    assert cfg.violation_fraction == 0.3 and cfg.use_recovery and cfg.device == "cpu"


def test_json_round_trip_is_exact() -> None:
    cfg = AgentConfig(
        obs_dim=10,
        risk_obs_idx=(0, 1, 2, 3, 4, 5, 9),
        obs_offset=(0, 0, 0, 0, 0, 0, 0.5, 0, 0.25, 0),
        obs_scale=(40, 40, 40, 4, 4, 4, 0.15, 0.15, 0.15, 6),
        autotune_alpha=False,
        seed=7,
    )
    text = json.dumps(cfg.to_dict(), allow_nan=False)
    assert AgentConfig.from_dict(json.loads(text)) == cfg


def test_none_defaults_follow_obs_dim_for_the_tank_ablation() -> None:
    # The ablation appends tank energy as obs entry 9 and shows it to the safety critic.
    cfg = AgentConfig(obs_dim=10, risk_obs_idx=(0, 1, 2, 3, 4, 5, 9))
    assert cfg.task_obs_idx == tuple(range(10))
    assert len(cfg.obs_offset) == len(cfg.obs_scale) == 10
    agent = Agent(dataclasses.replace(cfg, hidden=8))
    assert agent.safety_critic.view.dim == 7 and agent.actor.view.dim == 10


def test_config_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        AgentConfig().gamma = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("obs_dim", 0),
        ("act_dim", -1),
        ("hidden", 0),
        ("batch_size", 2.5),
        ("gamma", 1.0),
        ("gamma", 0.0),
        ("gamma_safe", 1.2),
        ("eps_risk", 1.0),
        ("eps_risk", 0.0),
        ("violation_fraction", 1.0),
        ("violation_fraction", -0.1),
        ("tau", 0.0),
        ("tau_safe", 1.5),
        ("lr", 0.0),
        ("lr", float("nan")),
        ("alpha", -0.2),
        ("target_entropy", float("inf")),
        ("seed", -1),
        ("risk_obs_idx", (0, 9)),
        ("risk_obs_idx", ()),
        ("task_obs_idx", (0, 0, 1)),
        ("obs_offset", (0.0,) * 8),
        ("obs_scale", (1.0,) * 8 + (0.0,)),
        ("autotune_alpha", "yes"),
        ("device", ""),
        ("task_replay_capacity", 0),
    ],
)
def test_invalid_values_name_the_field_and_value(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"AgentConfig\.{field}=") as err:
        AgentConfig(**{field: value})
    assert "expected" in str(err.value)


def test_from_dict_rejects_unknown_fields() -> None:
    with pytest.raises(ValueError, match="learning_rate"):
        AgentConfig.from_dict({"learning_rate": 1e-3})

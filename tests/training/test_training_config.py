"""TrainConfig: checks with clear messages, and the command line generated from it."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from training import TrainConfig
from training.options import add_options, field_docs, from_namespace, option_flag, to_argv


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"config": "eb"}, "not an experiment name"),
        ({"actors": 0}, "--actors=0 must be >= 1"),
        ({"env_steps": 0}, "--env-steps=0 must be >= 1"),
        ({"warmup": 2.5}, "--warmup=2.5 must be an integer"),
        ({"updates_per_step": float("nan")}, "--updates-per-step=nan"),
        ({"eps_risk": 1.0}, "--eps-risk=1.0 must be in (0, 1)"),
        ({"violation_fraction": -0.1}, "--violation-fraction=-0.1"),
        ({"gamma_safe": 1.0}, "--gamma-safe=1.0"),
        ({"gamma": 0.0}, "--gamma=0.0"),
        ({"switch_explore": 1.5}, "--switch-explore=1.5"),
        ({"energy_cost": -1.0}, "--energy-cost=-1.0 must be a finite reward per joule"),
        ({"energy_cost": float("inf")}, "--energy-cost=inf"),
        ({"energy_cost": True}, "--energy-cost=True"),
        ({"budget_margin": 1.0}, "--budget-margin=1.0 must be a share of the budget in [0, 1)"),
        ({"budget_margin": -0.1}, "--budget-margin=-0.1"),
        ({"task_record": "both"}, "--task-record"),
        ({"tank_mode": "on"}, "--tank-mode='on' is not one of ['off', 'monitor', 'filter']"),
        ({"pretrain_data": "d", "learner": "sac", "offline_replay": "both"}, "no risk replay"),
        ({"pretrain_data": "d", "resume": "r"}, "cannot be combined with --resume"),
        ({"ray": False, "actors": 2}, "without Ray"),
        ({"setpoint": "absolute"}, "--setpoint='absolute' is not one of"),
        ({"windup": 0.0}, "--windup=0.0 must be a finite distance > 0"),
        ({"risk_state": "position"}, "--risk-state='position' is not one of"),
    ],
)
def test_bad_values_name_the_value_and_what_is_allowed(changes, message):
    with pytest.raises(ValueError) as e:
        TrainConfig(**changes).validate()
    assert message in str(e.value)


def test_defaults_are_valid_and_pretraining_defaults_follow_the_learner():
    assert TrainConfig().validate().pretrain_source == "auto"
    assert TrainConfig(learner="sac").pretrain_source == "none"
    assert TrainConfig(resume="runs/x").pretrain_source == "none"
    assert TrainConfig(pretrain_data="data").pretrain_source == "data"


def test_energy_cost_defaults_to_200_per_budget_where_the_budget_is_enforced():
    assert TrainConfig(config="eb4").effective_energy_cost == pytest.approx(50.0)
    assert TrainConfig(config="eb8-ef7").effective_energy_cost == pytest.approx(25.0)
    assert TrainConfig(config="agnostic").effective_energy_cost == 0.0
    # Given explicitly, it is what it says, the paper's 0 included.
    assert TrainConfig(config="eb4", energy_cost=0.0).effective_energy_cost == 0.0
    assert TrainConfig(config="agnostic", energy_cost=5.0).effective_energy_cost == 5.0


def test_every_field_has_a_one_line_docstring_and_a_role():
    docs = field_docs(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        assert docs.get(f.name), f"{f.name} has no docstring"
        assert f.metadata.get("role") in ("run", "train", "output"), f.name


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_options(p, TrainConfig, dataclasses.fields(TrainConfig))
    return p


def test_the_command_line_round_trips_every_field():
    p = _parser()
    assert from_namespace(TrainConfig, p.parse_args([])) == TrainConfig()
    cfg = TrainConfig(
        config="eb8-ef7", seed=3, actors=2, env_steps=123, out="o", progress=False, ray=False,
        updates_per_step=0.5, tank_mode="filter", reward="distance", risk_state="wrench+position",
        eps_risk=0.4, learner="sac", pretrain_data="none", rerun="none", trace_every=0,
    )  # fmt: skip
    argv = to_argv(cfg, dataclasses.fields(TrainConfig))
    assert "--no-progress" in argv and "--no-ray" in argv and "--learner" in argv
    assert from_namespace(TrainConfig, p.parse_args(argv)) == cfg


def test_flags_follow_the_field_names_and_help_comes_from_the_docstrings():
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert option_flag(fields["env_steps"]) == "--env-steps"
    assert option_flag(fields["progress"]) == "--no-progress"  # True by default
    assert option_flag(fields["recovery_sample"]) == "--recovery-sample"  # False by default
    text = _parser().format_help()
    assert "episode time limit in env steps (default: 200)" in " ".join(text.split())
    with pytest.raises(SystemExit):
        _parser().parse_args(["--reward", "bogus"])  # choices from the Literal type


def test_learner_threads_by_cpus():
    """The learner takes every CPU of the run (its rollout actors mostly wait on it); an
    explicit --learner-threads wins; 1 to 4 otherwise."""
    from training.trainer import learner_threads

    auto = TrainConfig()
    assert learner_threads(auto, 2) == 2  # the rollout actors mostly wait on the learner
    assert learner_threads(auto, 16) == 4
    assert learner_threads(auto, 1) == 1
    assert learner_threads(auto, 0.5) == 1  # never fewer than one
    assert learner_threads(auto.replace(learner_threads=3), 2) == 3


def test_choices_come_from_the_literal_types():
    """The env's, the agent's and the learner's names are defined once; TrainConfig's fields,
    its checks and the command line's choices all read those Literal types."""
    import typing

    from maze.env import RISK_STATES, SETPOINTS, RiskState, Setpoint
    from maze.reward import REWARDS, Reward
    from training.config import LEARNERS, LearnerName

    hints = typing.get_type_hints(TrainConfig)
    assert (hints["reward"], hints["setpoint"]) == (Reward, Setpoint)
    assert (hints["risk_state"], hints["learner"]) == (RiskState, LearnerName)
    for name, allowed in [("reward", REWARDS), ("setpoint", SETPOINTS),
                          ("risk_state", RISK_STATES), ("learner", LEARNERS)]:  # fmt: skip
        assert allowed == typing.get_args(hints[name])
        with pytest.raises(ValueError, match="is not one of") as e:
            TrainConfig(**{name: "bogus"}).validate()
        assert str(list(allowed)) in str(e.value)
        action = next(a for a in _parser()._actions if a.dest == name)
        assert action.choices == list(allowed)


def test_no_recovery_is_the_deprecated_spelling_of_learner_sac(capsys):
    from services import cli

    p = _parser()
    assert from_namespace(TrainConfig, p.parse_args(["--no-recovery"])).learner == "sac"
    assert "--no-recovery is deprecated; use --learner sac" in capsys.readouterr().err
    both = p.parse_args(["--learner", "sac", "--no-recovery"])
    assert from_namespace(TrainConfig, both).learner == "sac"
    assert from_namespace(TrainConfig, p.parse_args([])).learner == "recovery-rl"
    assert "deprecated: the same as --learner sac" in " ".join(p.format_help().split())
    # Another learner besides it is refused before any work, as before.
    assert cli.main(["train", "--no-recovery", "--learner", "sac-lag"]) == 2
    assert "--no-recovery is --learner sac; it cannot be combined with --learner sac-lag" in (
        capsys.readouterr().err
    )


@pytest.mark.parametrize(
    ("params", "name"),
    [
        ({}, "recovery-rl"),
        ({"learner": "sac-lag"}, "sac-lag"),
        ({"learner": "sac", "config": "agnostic"}, "sac"),  # a table row
        ({"learner": None}, "recovery-rl"),
        # A marker or a script's changes from before --learner: plain SAC was no_recovery.
        ({"env_steps": 30000, "no_recovery": True}, "sac"),
        ({"learner": "recovery-rl", "no_recovery": True}, "sac"),
        ({"learner": "recovery-rl", "no_recovery": False}, "recovery-rl"),
        # An agent config (a checkpoint without run metadata).
        ({"algorithm": "sac-lag", "use_recovery": False}, "sac-lag"),
        ({"algorithm": "recovery-rl", "use_recovery": False}, "sac"),
        ({"algorithm": "recovery-rl", "use_recovery": True}, "recovery-rl"),
    ],
)
def test_learner_name_reads_every_record(params, name):
    from training.config import learner_name

    assert learner_name(params) == name


def test_fields_are_ordered_by_section_and_a_section_reads_as_a_dict():
    from training.config import SECTIONS

    tags = [f.metadata.get("section") for f in dataclasses.fields(TrainConfig)]
    assert set(tags) == set(SECTIONS), "every section has fields, every field a section"
    runs = [t for i, t in enumerate(tags) if i == 0 or tags[i - 1] != t]
    assert runs == list(SECTIONS), "one contiguous run of fields per section, in SECTIONS order"
    assert TrainConfig.sections() == list(SECTIONS.items())
    cfg = TrainConfig(learner="sac-lag", cost_limit=2.0, lagrange_window=4)
    assert cfg.section("sac_lag") == {
        "cost_limit": 2.0,
        "lagrange_kp": 1.0,
        "lagrange_ki": 0.1,
        "lagrange_kd": 0.0,
        "lagrange_window": 4,
    }
    assert {k: v for name, _ in cfg.sections() for k, v in cfg.section(name).items()} == (
        cfg.to_dict()
    )
    with pytest.raises(ValueError, match=r"section 'sac-lag' is not one of \['run', 'env'"):
        cfg.section("sac-lag")


@pytest.mark.parametrize(
    ("command", "roles"), [("train", ("run", "train", "output")), ("sweep", ("train", "output"))]
)
def test_help_shows_one_argument_group_per_section(command, roles):
    """``passive-rl train --help`` (and the trial options of ``sweep``) in one group per
    section, each with exactly the flags of its fields."""
    from services.cli import build_parser
    from training.config import SECTIONS

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    groups = {g.title: g for g in sub.choices[command]._action_groups}
    chosen = TrainConfig.fields_with_role(*roles)
    for name, title in SECTIONS.items():
        want = {option_flag(f) for f in chosen if f.metadata["section"] == name}
        if name == "learner":
            want.add("--no-recovery")  # the deprecated alias, beside the field it sets
        have = {s for a in groups[title]._group_actions for s in a.option_strings}
        assert have == want, title


def test_bounds_name_the_interval_and_refuse_what_is_not_a_finite_number():
    from training.config import Bounds

    share = Bounds(0, 1, "[)")
    assert share.describe() == "in [0, 1)"
    assert share.admits(0) and share.admits(0.5) and not share.admits(1.0)
    assert not any(share.admits(v) for v in (True, "0.5", None, float("nan")))
    with pytest.raises(ValueError, match=r"Bounds.ends='\[\[' is not one of"):
        Bounds(0, 1, "[[")


def test_flow_cost_defaults_to_10_where_the_flow_limit_is_enforced():
    from training.config import FLOW_COST_DEFAULT

    assert FLOW_COST_DEFAULT == 10.0
    assert TrainConfig(config="eb8-ef7").effective_flow_cost == 10.0
    assert TrainConfig(config="eb8-ef3", flow_cost=2.5).effective_flow_cost == 2.5
    assert TrainConfig(config="eb8-ef7", flow_cost=0.0).effective_flow_cost == 0.0  # the paper's
    # Without a flow limit the term has nothing to measure against: 0, given or not.
    assert TrainConfig(config="eb8").effective_flow_cost == 0.0
    assert TrainConfig(config="agnostic", flow_cost=10.0).effective_flow_cost == 0.0
    with pytest.raises(ValueError, match=r"--flow-cost=-1\.0"):
        TrainConfig(flow_cost=-1.0).validate()

"""The evaluation actor runs a policy with the setpoint semantics it was trained with."""

from __future__ import annotations

from actors.evaluation import EvaluationActor, setpoint_settings


def _checkpoint(path, run):
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    extra = {"env": env_spaces_meta()}
    if run is not None:
        extra["run"] = run
    save_checkpoint(path, Agent(maze_agent_config(seed=0)), extra_meta=extra)
    return str(path)


def test_setpoint_settings_default_to_the_measured_setpoint():
    assert setpoint_settings({}) == {"setpoint": "measured", "windup": 0.06, "task": "maze"}
    meta = {"extra": {"run": {"setpoint": "integrated", "windup": 0.04}}}
    assert setpoint_settings(meta) == {"setpoint": "integrated", "windup": 0.04, "task": "maze"}
    peg = {"extra": {"run": {"task": "peg-in-hole"}}}
    assert setpoint_settings(peg)["task"] == "peg-in-hole"


def test_each_checkpoint_gets_an_env_with_its_own_setpoint(tmp_path):
    old = _checkpoint(tmp_path / "old", {"env_config": "agnostic", "seed": 0})
    new = _checkpoint(
        tmp_path / "new", {"env_config": "agnostic", "seed": 0, "setpoint": "integrated"}
    )
    actor = EvaluationActor()
    for ckpt in (old, new):
        recs = actor.evaluate(ckpt, "agnostic", "monitor", [0], max_steps=3)
        assert len(recs) == 1
    kinds = sorted(env.unwrapped.setpoint_kind for env in actor._envs.values())
    assert kinds == ["integrated", "measured"]


def test_a_checkpoint_of_other_dimensions_is_refused_with_the_task_s_own(tmp_path):
    from dataclasses import replace

    import pytest

    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    path = tmp_path / "wide"
    agent = Agent(replace(maze_agent_config(seed=0), act_dim=5))
    save_checkpoint(path, agent, extra_meta={"env": env_spaces_meta()})
    with pytest.raises(ValueError, match="act_dim=5; the maze task needs 9 and 4"):
        EvaluationActor().evaluate(str(path), "agnostic", "monitor", [0], max_steps=3)

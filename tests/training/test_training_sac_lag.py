"""`train(TrainConfig(learner="sac-lag"))` end to end, in process without Ray (real MuJoCo,
torch): checkpoint, the multipliers in the metrics, resume, grouping, evaluation, serving."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

from learner import LagrangianAgent, load_checkpoint
from training import TrainConfig, train
from training.rundir import RunDir

BASE = TrainConfig(
    learner="sac-lag", ray=False, env_steps=300, warmup=150, max_steps=30, random_warmup=40,
    lagrange_window=2, progress=False, rerun="none", eval_every=0, eval_episodes=1,
)  # fmt: skip


def _rows(out) -> list[dict]:
    return [json.loads(line) for line in RunDir(out).metrics.read_text().splitlines()]


def _pid(rows: list[dict], cfg: TrainConfig) -> float:
    """The force multiplier the PID rule gives for the run's episodes (one actor): those that
    began after the random warm-up, in windows of lagrange_window, as the learner saw them."""
    episodes = [r for r in rows if r["kind"] == "episode"]
    end = np.cumsum([r["steps"] for r in episodes])
    costs = [
        float(r["violation_force"])
        for r, e in zip(episodes, end, strict=True)
        if e - r["steps"] >= cfg.random_warmup
    ]
    lam = integral = prev = 0.0
    n = cfg.lagrange_window
    for k in range(len(costs) // n):
        j = sum(costs[k * n : (k + 1) * n]) / n
        e = j - cfg.cost_limit
        integral = max(0.0, integral + e)
        rise = max(0.0, j - prev) if k else 0.0
        prev = j
        lam = max(0.0, cfg.lagrange_kp * e + cfg.lagrange_ki * integral + cfg.lagrange_kd * rise)
    return lam


@pytest.fixture(scope="module")
def lone(tmp_path_factory):
    """A short sac-lag run of seed 0, and its metrics rows as the first session left them."""
    out = tmp_path_factory.mktemp("sac_lag") / "run"
    cfg = BASE.replace(out=str(out))
    result = train(cfg)
    return cfg, result, _rows(out)


@pytest.mark.slow
def test_a_sac_lag_run_checkpoints_records_its_multipliers_resumes_and_is_evaluated(lone):
    from actors.evaluation import EvaluationActor
    from deploy import protocol as P
    from deploy.server import PolicyServer

    cfg, result, rows = lone
    assert (result.env_steps, result.updates) == (300, 150)
    agent, meta = load_checkpoint(result.checkpoint)
    assert isinstance(agent, LagrangianAgent) and agent.updates == 150
    assert meta["config"]["algorithm"] == "sac-lag"
    assert meta["config"]["constraints"] == ["force"]  # agnostic enforces force only
    assert meta["extra"]["run"]["learner"] == "sac-lag"
    assert meta["extra"]["run"]["pretrain"] is None  # no offline pre-training
    # Every episode record carries the multiplier; the learner's is the PID rule's value for
    # the episodes the run recorded.
    episodes = [r for r in rows if r["kind"] == "episode"]
    assert len(episodes) == result.episodes >= 8
    assert all(r["lagrange_force"] >= 0.0 for r in episodes)
    assert agent.multipliers[0] == pytest.approx(_pid(rows, cfg), abs=1e-12)
    # The untrained policy hits walls: the multiplier has risen, and the records show it.
    assert agent.multipliers[0] > 0 and max(r["lagrange_force"] for r in episodes) > 0
    assert not any(r["recovery_rate"] for r in episodes)  # no recovery policy

    # Resumed, with evaluations in the run (the final one of the last weights).
    more = train(cfg.replace(resume=cfg.out, env_steps=360, eval_every=50))
    assert (more.env_steps, more.updates, more.counters["resumes"]) == (360, 210, 1)
    assert more.last_eval is not None and more.last_eval["updates"] == 210
    again, _ = load_checkpoint(more.checkpoint)
    all_rows = _rows(cfg.out)
    assert all_rows[: len(rows)] == rows
    assert any(r["kind"] == "eval" for r in all_rows[len(rows) :])
    assert again.multipliers[0] == pytest.approx(_pid(all_rows, cfg), abs=1e-12)

    # The model test's evaluation actor and the policy server load and act with it.
    records = EvaluationActor().run_episodes(str(more.checkpoint), "agnostic", "monitor", 2, 0, 30)
    assert len(records) == 2 and all(1 <= r["steps"] <= 30 for r in records)
    server = PolicyServer(more.checkpoint)
    assert server.policy is None and server.served.engine.startswith("torch")
    obs = np.zeros(9, np.float32)
    obs[6:] = (0.5, 0.0, 0.1)
    act = P.decode_action(server.handle(P.encode_observation(1, 1, 0, obs)))
    assert act.policy_version == again.version and np.all(np.abs(act.action) <= 1)
    want, info = again.act(obs, deterministic=True)
    np.testing.assert_allclose(act.action, want, atol=1e-6)
    assert act.risk == pytest.approx(info["risk"], abs=1e-6)


@pytest.mark.slow
def test_sac_lag_seeds_in_a_group_run_exactly_as_alone(lone, tmp_path):
    from training.trainer import train_group

    _, result, rows = lone
    group = train_group([BASE.replace(seed=s, out=str(tmp_path / f"g{s}")) for s in (0, 1)])
    # The same run, row by row. (Without in-run evaluations: with them, the lone and the group
    # driver note a train chunk's end at different rows, for every learner.)
    assert _rows(tmp_path / "g0") == rows
    assert _rows(tmp_path / "g1") != rows
    assert (group[0].episodes, group[0].updates) == (result.episodes, result.updates)
    agent, _ = load_checkpoint(group[1].checkpoint)
    assert isinstance(agent, LagrangianAgent) and agent.updates == 150


def test_the_learner_option_and_its_checks():
    from training.options import add_options, from_namespace

    p = argparse.ArgumentParser()
    add_options(p, TrainConfig, dataclasses.fields(TrainConfig))
    ns = p.parse_args(["--learner", "sac-lag", "--cost-limit", "0.2", "--lagrange-ki", "0.5"])
    cfg = from_namespace(TrainConfig, ns)
    assert (cfg.learner, cfg.cost_limit, cfg.lagrange_ki) == ("sac-lag", 0.2, 0.5)
    assert cfg.validate().pretrain_source == "none"
    # Offline data seed its task and cost replays (nothing to pre-train).
    assert cfg.replace(pretrain_data="d").validate().offline_kept == "both"
    with pytest.raises(ValueError, match="--offline-replay=none with --learner sac-lag"):
        cfg.replace(pretrain_data="d", offline_replay="none").validate()
    with pytest.raises(SystemExit):
        p.parse_args(["--learner", "ppo"])
    assert TrainConfig(learner="sac").pretrain_source == "none"
    with pytest.raises(ValueError, match="cannot be combined with --learner sac-lag"):
        from_namespace(TrainConfig, p.parse_args(["--no-recovery", "--learner", "sac-lag"]))
    for changes, message in [
        ({"learner": "sac", "pretrain_data": "d", "offline_replay": "risk"}, "no risk replay"),
        ({"cost_limit": -0.1}, "--cost-limit=-0.1"),
        ({"lagrange_kd": float("inf")}, "--lagrange-kd=inf"),
        ({"lagrange_window": 0}, "--lagrange-window=0 must be >= 1"),
    ]:
        with pytest.raises(ValueError, match=message):
            TrainConfig(**changes).validate()


@pytest.mark.slow
def test_a_sac_lag_run_on_ray_with_three_constraints(tmp_path):
    out = tmp_path / "ray"
    cfg = BASE.replace(config="eb8-ef7", ray=True, env_steps=150, warmup=75, out=str(out))
    result = train(cfg)
    assert (result.env_steps, result.updates) == (150, 75)
    agent, meta = load_checkpoint(result.checkpoint)
    assert isinstance(agent, LagrangianAgent)
    assert meta["config"]["constraints"] == ["force", "tank", "flow"]  # all enforced
    episodes = [r for r in _rows(out) if r["kind"] == "episode"]
    names = ("lagrange_force", "lagrange_tank", "lagrange_flow")
    assert episodes and all(set(names) <= set(r) for r in episodes)

"""`train(TrainConfig(...))` as a library call, in process without Ray (real MuJoCo, torch)."""

from __future__ import annotations

import json

import pytest

from learner import load_checkpoint
from training import TrainConfig, train
from training.rundir import RunDir


@pytest.mark.slow
def test_a_run_without_ray_trains_checkpoints_and_resumes(tmp_path):
    import ray

    out = tmp_path / "run"
    cfg = TrainConfig(
        ray=False, env_steps=120, warmup=60, max_steps=30, pretrain_data="none",
        progress=False, out=str(out), rerun="none", eval_every=30, eval_episodes=1,
    )  # fmt: skip
    result = train(cfg)
    assert not ray.is_initialized()  # nothing started Ray
    assert (result.env_steps, result.updates, result.actors) == (120, 60, 1)
    assert result.last_eval is not None and result.last_eval["updates"] == 60
    assert "final evaluation" in result.summary() and str(result.checkpoint) in result.summary()
    rows = [json.loads(line) for line in RunDir(out).metrics.read_text().splitlines()]
    episodes = [r for r in rows if r["kind"] == "episode"]
    assert len(episodes) == result.episodes >= 4
    assert all(r["updates"] <= max(0, r["env_steps"] - 60) for r in episodes)
    agent, meta = load_checkpoint(result.checkpoint)
    assert agent.updates == 60 and meta["extra"]["counters"]["env_steps"] == 120
    assert RunDir(out).load_actor_states(1) is not None

    resumed = train(cfg.replace(resume=str(out), env_steps=180, eval_every=0))
    assert (resumed.env_steps, resumed.updates) == (180, 120)
    assert resumed.counters["resumes"] == 1
    # The fragment count goes on over the resume (60 more steps at 50 per fragment: 2 more).
    assert resumed.counters["fragments"] == result.counters["fragments"] + 2

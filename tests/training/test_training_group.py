"""Seeds trained together in one group learner (real MuJoCo, torch; Ray where named)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from learner import load_checkpoint
from training import TrainConfig, train
from training.driver import Driver
from training.rundir import ACTORS_FILE, RunDir, load_replays
from training.trainer import check_group, train_group

BASE = TrainConfig(
    ray=False, env_steps=120, warmup=60, max_steps=30, pretrain_data="none", progress=False,
    rerun="none", eval_every=30, eval_episodes=1,
)  # fmt: skip


def _rows(out):
    return [json.loads(line) for line in RunDir(out).metrics.read_text().splitlines()]


@pytest.mark.slow
def test_a_seed_in_a_group_runs_exactly_as_alone_and_resumes_alone(tmp_path):
    group = train_group([BASE.replace(seed=s, out=str(tmp_path / f"g{s}")) for s in (0, 1)])
    alone = train(BASE.replace(seed=1, out=str(tmp_path / "alone1")))
    # Same actor stream, same batches, the same stacked update: the same run, row by row.
    assert _rows(tmp_path / "g1") == _rows(tmp_path / "alone1")
    assert (group[1].episodes, group[1].successes) == (alone.episodes, alone.successes)
    assert _rows(tmp_path / "g0") != _rows(tmp_path / "g1")  # the seeds stay independent
    a, _ = load_checkpoint(group[1].checkpoint)
    b, _ = load_checkpoint(alone.checkpoint)
    for k, v in a.state_dict().items():
        if not k.startswith("rng."):
            np.testing.assert_allclose(v.numpy(), b.state_dict()[k].numpy(), atol=1e-6, err_msg=k)
    # A grouped seed's directory is a lone run's: it resumes alone, and goes on as it would.
    more = train(BASE.replace(seed=1, resume=str(tmp_path / "g1"), env_steps=180))
    assert (more.env_steps, more.updates) == (180, 120)
    assert RunDir(tmp_path / "g1").load_actor_states(1) is not None


@pytest.mark.slow
def test_a_group_resumes_together(tmp_path):
    cfgs = [BASE.replace(seed=s, out=str(tmp_path / f"g{s}"), eval_every=0) for s in (2, 3)]
    train_group(cfgs)
    before = [load_replays(RunDir(c.out).checkpoint)["task_replay"]["obs"].copy() for c in cfgs]
    again = train_group([c.replace(resume=c.out, env_steps=170) for c in cfgs])
    for r, c, obs in zip(again, cfgs, before, strict=True):
        assert (r.env_steps, r.updates, r.counters["resumes"]) == (170, 110, 1)
        replay = load_replays(RunDir(c.out).checkpoint)["task_replay"]["obs"]
        np.testing.assert_array_equal(replay[:120], obs)


@pytest.mark.parametrize(
    ("cfgs", "message"),
    [
        ([], "at least one"),
        ([BASE.replace(seed=0), BASE.replace(seed=1, warmup=10)], "not in ['warmup']"),
        ([BASE.replace(seed=0), BASE.replace(seed=0, out="x")], "seeds of a group must differ"),
        ([BASE.replace(seed=0, out="d"), BASE.replace(seed=1, out="d")], "own directories"),
    ],
)
def test_a_group_is_seeds_of_one_setup(cfgs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        check_group(cfgs)


@pytest.mark.slow
def test_a_grouped_seed_survives_a_killed_rollout_actor_on_ray(tmp_path, capsys):
    import os
    import signal

    import ray

    class KillOnce(Driver):
        killed = False

        def _on_collect(self, ref, i, n, expected_version):
            super()._on_collect(ref, i, n, expected_version)
            if not KillOnce.killed and self.env_steps >= 100:
                KillOnce.killed = True
                self._submit_collects()
                pid = ray.get(self.actors[0].__ray_call__.remote(lambda actor: os.getpid()))
                os.kill(pid, signal.SIGKILL)

    cfgs = [
        BASE.replace(ray=True, seed=s, out=str(tmp_path / f"g{s}"), env_steps=240, warmup=200,
                     eval_every=0)
        for s in (0, 1)
    ]  # fmt: skip
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        results = train_group(cfgs, driver_cls=KillOnce)
    finally:
        ray.shutdown()
    assert KillOnce.killed and "gone for good" not in capsys.readouterr().err
    for r, c in zip(results, cfgs, strict=True):
        assert (r.env_steps, r.updates, r.lost_actors) == (240, 40, 0)
        _, meta = load_checkpoint(r.checkpoint)
        counters = meta["extra"]["counters"]
        assert counters["env_steps"] == 240 and counters["episodes"] == len(_rows(c.out))
        assert (RunDir(c.out).checkpoint / ACTORS_FILE).is_file()
    restarts = [load_checkpoint(r.checkpoint)[1]["extra"]["counters"]["actor_restarts"]
                for r in results]  # fmt: skip
    assert sorted(restarts)[-1] >= 1  # the lane whose actor died noticed it

"""``passive-rl train`` end to end (in-process through services.cli.main, local Ray)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from actors.agents import maze_agent_config
from learner import load_checkpoint
from services import cli
from training import TrainConfig, train
from training.driver import Driver
from training.rundir import ACTORS_FILE, CHECKPOINT_DIR, METRICS_FILE, load_replays


@pytest.fixture(autouse=True)
def _no_cluster(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of its own


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray for the module; `train` uses it as is and kills its own actors."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


def _train(out, *extra):
    return cli.main(
        [
            "train",
            "--config",
            "agnostic",
            "--actors",
            "2",
            "--no-progress",
            "--pretrain-data",
            "none",
            "--out",
            str(out),
            *extra,
        ]
    )


@pytest.mark.slow
def test_train_end_to_end_then_resume(tmp_path, capsys, request):
    import ray

    assert not ray.is_initialized()  # the first run starts (and stops) its own local Ray
    out = tmp_path / "run"
    assert (
        _train(
            out,
            "--env-steps",
            "400",
            "--warmup",
            "200",
            "--max-steps",
            "60",
            "--eval-every",
            "150",
            "--eval-episodes",
            "1",
            "--checkpoint-every",
            "100",
        )
        == 0
    )
    summary = capsys.readouterr().out
    assert "400 env steps, 200 updates" in summary

    rows = [json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines()]
    episodes = [r for r in rows if r["kind"] == "episode"]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert len(episodes) >= 4  # 400 steps of at most 60-step episodes over 2 actors
    assert [r["episode"] for r in episodes] == list(range(1, len(episodes) + 1))
    assert {r["actor"] for r in episodes} == {0, 1}
    for r in episodes:
        assert 1 <= r["steps"] <= 60 and 0 <= r["recovery_rate"] <= 1
        assert r["updates"] <= max(0, r["env_steps"] - 200)  # never ahead of the ratio
        assert {"violation_force", "violation_tank", "violation_flow", "energy_used"} <= set(r)
    assert len(evals) >= 2  # at 150 updates and the final one
    assert evals[-1]["updates"] == 200 and len(evals[-1]["episodes"]["success"]) == 1

    ckpt = out / CHECKPOINT_DIR
    agent, meta = load_checkpoint(ckpt, expected_config=maze_agent_config(0))
    assert agent.updates == 200
    counters = meta["extra"]["counters"]
    assert counters["env_steps"] == 400 and counters["updates"] == 200
    assert counters["episodes"] == len(episodes)
    # Both actors get turns (round robin under the rate limit), none is starved.
    assert sum(counters["steps_per_actor"]) == 400 and min(counters["steps_per_actor"]) >= 100
    assert meta["extra"]["run"]["env_config"] == "agnostic"
    replays = load_replays(ckpt)
    assert replays["task_replay"]["obs"].shape == (400, 9)
    assert int(replays["risk_replay"]["size"]) == 400
    first_obs = replays["task_replay"]["obs"].copy()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp dirs left

    # The Rerun recording, read back: one row per episode on the env_steps timeline, the
    # learner's chunks, the evaluations, and the tick-level energy of each actor's first
    # episode (--trace-every 50), with the run's own episode numbers.
    from deploy.recording import read_entities

    rows_of = read_entities(out / "training.rrd")
    assert rows_of["/training/success_rate"] == len(episodes)
    assert rows_of["/training/violation_rate/flow"] == len(episodes)
    assert rows_of["/learner/critic_loss"] >= 200 // 25
    assert rows_of["/eval/success_rate"] == len(evals)
    first = {a: next(r for r in episodes if r["actor"] == a) for a in (0, 1)}
    for r in first.values():  # every tick (an enforced violation ends its step early)
        ticks = rows_of[f"/energy/ep{r['episode']:05d}/tank"]
        assert 100 * (r["steps"] - 1) < ticks <= 100 * r["steps"]
    assert sum(k.startswith("/energy/ep") and k.endswith("/tank") for k in rows_of) == 2
    # The robot in 3-D: each traced episode's poses, one per env step, on env_steps.
    traced = sum(r["steps"] for r in first.values())
    assert rows_of["/world/link7"] == rows_of["/world/tool_path"] == traced
    assert read_entities(out / "training.rrd", static=True)["/world/tool/geoms/capsules"] == 1

    assert not ray.is_initialized()

    # A fresh run into the same directory is refused; --resume continues it (on a Ray that
    # is already up, which the command uses as it is).
    request.getfixturevalue("ray_local")
    assert _train(out, "--env-steps", "500") == 2
    assert "--resume" in capsys.readouterr().err
    assert (
        _train(
            # --max-steps and --eps-risk are not repeated / differ: the run's own settings win.
            out,
            "--env-steps",
            "500",
            "--warmup",
            "200",
            "--eps-risk",
            "0.9",
            "--resume",
            str(out),
        )
        == 0
    )
    assert "500 env steps, 300 updates" in capsys.readouterr().out
    agent, meta = load_checkpoint(ckpt)
    assert agent.updates == 300 and meta["extra"]["counters"]["resumes"] == 1
    assert meta["extra"]["run"]["max_steps"] == 60 and agent.config.eps_risk == 0.65
    replays = load_replays(ckpt)
    assert replays["task_replay"]["obs"].shape == (500, 9)
    # The resumed run continues the same buffer: the first 400 transitions are kept as saved.
    np.testing.assert_array_equal(replays["task_replay"]["obs"][:400], first_obs)
    assert np.abs(replays["task_replay"]["obs"][400:]).sum() > 0
    rows2 = (out / METRICS_FILE).read_text().splitlines()
    assert len(rows2) > len(rows)
    assert (out / "training.resume1.rrd").is_file()  # the first recording is kept
    _assert_streams_continue(out, 500)


def _assert_streams_continue(out, env_steps):
    """Every actor's stream is continuous over the resumes: its finished episodes plus the one
    running at the end add up to every step it collected (none lost at a resume)."""
    with np.load(out / CHECKPOINT_DIR / ACTORS_FILE) as z:
        states = {k: z[k] for k in z.files}
    episodes = [
        json.loads(line)
        for line in (out / METRICS_FILE).read_text().splitlines()
        if json.loads(line)["kind"] == "episode"
    ]
    totals = 0
    for i in sorted({int(k.split(".")[0]) for k in states}):
        total, n_eps, running, _ = states[f"{i}.counters"].tolist()
        mine = [e["steps"] for e in episodes if e["actor"] == i]
        assert len(mine) == n_eps and sum(mine) + running == total, i
        totals += total
    assert totals == env_steps


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--config", "eb"], "not an experiment name"),
        (["--config", "agnostic", "--actors", "0"], "--actors=0 must be >= 1"),
        (["--config", "agnostic", "--env-steps", "0"], "--env-steps=0"),
        (["--config", "agnostic", "--updates-per-step", "nan"], "--updates-per-step"),
        (["--config", "agnostic", "--resume", "/nonexistent/run"], "no checkpoint"),
        (["--config", "eb8", "--pretrain-data", "/nonexistent/data"], "/nonexistent/data"),
    ],
)
def test_bad_input_fails_fast_with_exit_code_2(tmp_path, capsys, monkeypatch, argv, message):
    from training import trainer

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray must not start on bad input")

    monkeypatch.setattr(trainer, "ray_session", no_ray)
    assert cli.main(["train", *argv, "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "passive-rl train: error:" in err and message in err
    assert not (tmp_path / "x").exists()


def test_more_actors_than_cpus_is_a_clear_error(ray_local, tmp_path, capsys):
    # Before any work: the default pre-training would collect offline data first.
    assert cli.main(["train", "--actors", "3", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "more than the 2 CPU(s) Ray offers" in capsys.readouterr().err
    assert not (tmp_path / "x" / "offline").exists()
    assert ray_local.is_initialized()  # a Ray the command did not start stays up


@pytest.mark.slow
def test_a_sigkilled_rollout_actor_is_waited_for_and_used_again(ray_local, tmp_path, capsys):
    import os
    import signal
    import time

    ray = ray_local

    class KillOnce(Driver):
        killed_at: int | None = None

        def _busy(self, i):
            # Actor 1 waits for actor 0's first fragment, so the kill comes at step 50
            # whichever actor starts first: where actor 0 came up late, actor 1 had asked for
            # nearly every step by then, and no request was left for actor 0 to show the
            # restart.
            return super()._busy(i) or (i == 1 and KillOnce.killed_at is None)

        def _on_collect(self, ref, i, n, expected_version):
            super()._on_collect(ref, i, n, expected_version)
            if i == 0 and KillOnce.killed_at is None:
                KillOnce.killed_at = self.env_steps
                self._submit_collects()  # a request in flight on actor 0 ...
                pid = ray.get(self.actors[0].__ray_call__.remote(lambda actor: os.getpid()))
                os.kill(pid, signal.SIGKILL)  # ... dies with its worker process
                # Let Ray bring the actor back before the driver goes on: on a loaded machine
                # the other actor could otherwise collect every remaining step first.
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:
                    try:
                        ray.get(self.actors[0].ping.remote(), timeout=10)
                        break
                    except Exception:  # still restarting: its requests fail at once
                        time.sleep(0.5)

    out = tmp_path / "ft"
    # 600 steps: after the kill at step 50, actor 0 is asked again unless actor 1 collects
    # ten fragments while actor 0 collects one.
    cfg = TrainConfig(
        actors=2, env_steps=600, warmup=550, max_steps=40, pretrain_data="none",
        progress=False, out=str(out), eval_every=0,
    )  # fmt: skip
    result = train(cfg, driver_cls=KillOnce)
    captured = capsys.readouterr()
    assert KillOnce.killed_at == 50
    assert (result.env_steps, result.updates) == (600, 50) and not result.interrupted
    assert result.lost_actors == 0 and "lost" not in result.summary()
    assert "rollout actor 0 " in captured.err and "gone for good" not in captured.err
    _, meta = load_checkpoint(out / CHECKPOINT_DIR)
    counters = meta["extra"]["counters"]
    # Whether a request was in flight to fail with the actor (the rate limit may hold it back)
    # is a race; either way the restart is noticed (by the failure or by the new incarnation
    # of the actor) and the count exact.
    assert counters["actor_restarts"] >= 1 and counters["actor_failures"] in (0, 1)
    assert counters["env_steps"] == 600 and sum(counters["steps_per_actor"]) == 600
    assert load_replays(out / CHECKPOINT_DIR)["task_replay"]["obs"].shape == (600, 9)
    rows = [json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines()]
    assert counters["episodes"] == len(rows)
    # The restarted actor collected again after the kill, with the weights sent again ...
    assert any(r["actor"] == 0 and r["env_steps"] > KillOnce.killed_at + 50 for r in rows)
    # Only a request that was queued when actor 0 died can have run on it before the weights
    # came again (the driver then counts the restart and sends them): one fragment at most.
    unweighted = [(r["actor"], r["env_steps"]) for r in rows if r["version"] < 0]
    assert len(set(unweighted)) <= 1 and all(a == 0 for a, _ in unweighted), unweighted
    # ... and the final checkpoint holds both actors' streams, so a resume can continue them.
    assert (out / CHECKPOINT_DIR / ACTORS_FILE).is_file()


def test_stale_run_directory_and_bad_out_paths_fail_before_ray(tmp_path, capsys, monkeypatch):
    from training import trainer

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray must not start on bad input")

    monkeypatch.setattr(trainer, "ray_session", no_ray)
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / METRICS_FILE).write_text('{"kind": "episode", "episode": 1}\n')
    assert cli.main(["train", "--out", str(stale), "--pretrain-data", "none"]) == 2
    assert "earlier run that has no checkpoint" in capsys.readouterr().err
    assert (stale / METRICS_FILE).read_text().count("\n") == 1  # untouched
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert cli.main(["train", "--out", str(a_file), "--pretrain-data", "none"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert cli.main(["train", "--out", str(a_file / "sub"), "--pretrain-data", "none"]) == 2
    assert "cannot create or write" in capsys.readouterr().err


@pytest.mark.slow
def test_pretrain_on_offline_data_before_online_training(ray_local, tmp_path, capsys):
    from offline_data.behaviour import DEFAULT_PARAMS
    from offline_data.collect import WorkerStream, assemble
    from offline_data.dataset import save

    stream = WorkerStream(0, seed=5)
    table = assemble([[stream.collect(300), stream.collect(300)]])
    data = save(
        table,
        tmp_path / "data",
        collection={"seed": 5, "workers": 1, "fragment": 300},
        behaviour=DEFAULT_PARAMS,
    )
    out = tmp_path / "pre"
    argv = ["train", "--config", "eb8", "--actors", "1", "--env-steps", "100", "--warmup", "50"]
    argv += ["--max-steps", "40", "--no-progress", "--out", str(out)]
    argv += ["--pretrain-data", str(data), "--pretrain-updates", "20"]
    assert cli.main(argv) == 0
    assert "pretrained safety critic" in capsys.readouterr().err
    agent, meta = load_checkpoint(out / CHECKPOINT_DIR)
    assert agent.risk_updates == 20 and agent.updates == 50
    pre = meta["extra"]["run"]["pretrain"]
    assert pre["updates"] == 20 and pre["violations"] > 0 and pre["transitions"] > 0
    assert meta["extra"]["run"]["env_config"] == "eb8"


@pytest.mark.slow
def test_pretrain_auto_collects_the_offline_data_first(ray_local, tmp_path, capsys):
    """Recovery RL's default: no --pretrain-data means auto (collect, then pre-train)."""
    out = tmp_path / "auto"
    argv = [
        "train",
        "--config",
        "agnostic",
        "--actors",
        "1",
        "--env-steps",
        "60",
        "--warmup",
        "30",
        "--max-steps",
        "40",
        "--no-progress",
        "--out",
        str(out),
        "--pretrain-transitions",
        "600",
        "--pretrain-updates",
        "10",
    ]
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "collecting 600 offline transitions" in err and "pretrained safety critic" in err
    from offline_data.dataset import load

    assert len(load(out / "offline")) == 600
    agent, meta = load_checkpoint(out / CHECKPOINT_DIR)
    assert agent.risk_updates == 10
    assert meta["extra"]["run"]["pretrain"]["data"] == str(out / "offline")


@pytest.mark.slow
def test_samples_per_insert_ratio_is_exact_for_fractional_rates(ray_local, tmp_path, capsys):
    out = tmp_path / "ratio"
    argv = ["train", "--actors", "1", "--env-steps", "130", "--warmup", "60", "--fragment", "20"]
    argv += ["--pretrain-data", "none"]
    argv += ["--updates-per-step", "2.5", "--max-steps", "40", "--no-progress", "--out", str(out)]
    assert cli.main(argv) == 0
    assert "130 env steps, 175 updates" in capsys.readouterr().out  # floor(70 * 2.5)
    rows = [json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines()]
    for r in rows:
        assert r["updates"] <= int(max(0, r["env_steps"] - 60) * 2.5)


@pytest.mark.slow
def test_sigterm_checkpoints_and_resume_continues(tmp_path):
    """A run stopped by SIGTERM (Ctrl-C alike) leaves a checkpoint that --resume continues."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "services.cli",
        "train",
        "--pretrain-data",
        "none",
        "--env-steps",
        "100000",
        "--warmup",
        "100",
        "--max-steps",
        "40",
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        metrics = out / METRICS_FILE
        while time.monotonic() < deadline and proc.poll() is None:
            if metrics.is_file() and metrics.read_text().count("\n") >= 2:
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted at" in err
    _, meta = load_checkpoint(out / CHECKPOINT_DIR)
    done = meta["extra"]["counters"]["env_steps"]
    assert 0 < done < 100000
    argv = ["--env-steps", str(done + 60), "--actors", "1", "--resume", str(out)]
    assert _train(out, *argv) == 0
    _, meta = load_checkpoint(out / CHECKPOINT_DIR)
    assert meta["extra"]["counters"]["env_steps"] == done + 60
    _assert_streams_continue(out, done + 60)

"""``passive-rl evaluate`` (model-test, deploy, report) end to end on two tiny checkpoints."""

from __future__ import annotations

import csv
import json

import pytest

from services import cli
from training import report
from training.evaluation import find_runs, select_runs

EPISODES = 2
MAX_STEPS = 15


def _write_runs(root):
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    # As train writes them (extra.run), plus one with no run metadata (config from the path).
    for config, seed, with_meta in (
        ("agnostic", 0, True),
        ("agnostic", 1, True),
        ("eb8", 0, False),
    ):
        agent = Agent(maze_agent_config(seed=seed))
        extra = {"env": env_spaces_meta()}
        if with_meta:
            extra["run"] = {"env_config": config, "seed": seed, "tank_mode": "monitor"}
        save_checkpoint(root / config / f"seed{seed}" / "checkpoint", agent, extra_meta=extra)


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    runs = tmp_path_factory.mktemp("eval-runs") / "runs"
    _write_runs(runs)
    return runs


@pytest.fixture(scope="module")
def results(tmp_path_factory, runs_dir):
    """model-test (on a local Ray) and deploy (--local) through the CLI on runs_dir."""
    import os

    import ray

    os.environ["RAY_ADDRESS"] = "local"  # a Ray of its own
    root = tmp_path_factory.mktemp("eval")
    runs = runs_dir
    ray.init(num_cpus=2, include_dashboard=False)  # the commands use it as is
    try:
        common = ["--runs", str(runs), "--episodes", str(EPISODES), "--max-steps", str(MAX_STEPS)]
        rc_mt = cli.main(
            [
                "evaluate",
                "model-test",
                *common,
                "--seeds",
                "1",
                "--workers",
                "1",
                "--out",
                str(root / "mt"),
            ]
        )
    finally:
        ray.shutdown()
    # In this process: the same code path minus Ray (test_model_test_local_matches_ray).
    rc_dp = cli.main(
        ["evaluate", "deploy", *common, "--seeds", "1", "--local", "--out", str(root / "dp")]
    )
    assert rc_mt == 0 and rc_dp == 0
    return {"root": root, "runs": runs, "mt": root / "mt", "dp": root / "dp"}


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_find_and_select_runs(runs_dir, tmp_path):
    runs = runs_dir
    found = find_runs(runs)
    assert [(r.config, r.seed) for r in found] == [("agnostic", 0), ("agnostic", 1), ("eb8", 0)]
    picked = select_runs(found, 1)
    assert [(r.config, r.seed) for r in picked] == [("agnostic", 0), ("eb8", 0)]
    with pytest.raises(ValueError, match="no runs for"):
        select_runs(found, 1, "eb4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no run directories"):
        find_runs(tmp_path / "empty")


def test_model_test_table(results):
    rows = _rows(results["mt"] / "model_test.csv")
    assert [r["config"] for r in rows] == ["agnostic", "eb8"]
    assert list(rows[0]) == [
        "learner",
        "config",
        "seeds",
        "seed_list",
        "episodes_per_seed",
        "force_violations",
        "tank_violations",
        "flow_violations",
        "force_measured",
        "tank_measured",
        "flow_measured",
        "successes_mean",
        "successes_sd",
    ]
    agn, eb8 = rows
    assert agn["seeds"] == "1" and agn["seed_list"] == "0"
    # '-' where the config does not enforce the constraint (agnostic: force only).
    assert agn["tank_violations"] == "-" and agn["flow_violations"] == "-"
    assert agn["force_violations"] != "-"
    assert eb8["tank_violations"] != "-" and eb8["flow_violations"] == "-"
    episodes = _rows(results["mt"] / "episodes.csv")
    assert len(episodes) == 2 * EPISODES
    assert all(1 <= int(e["steps"]) <= MAX_STEPS for e in episodes)
    # duration: ticks run x 1 ms (100 ticks per step unless a violation cut the last one).
    for e in episodes:
        assert float(e["duration_s"]) <= int(e["steps"]) * 0.1 + 1e-9
    md = (results["mt"] / "model_test.md").read_text()
    assert "| agnostic | 1 |" in md and "| eb8 | 1 |" in md
    info = json.loads((results["mt"] / "run_info.json").read_text())
    assert info["command"].startswith("passive-rl evaluate model-test")
    assert {"python", "torch", "mujoco", "ray"} <= set(info["versions"])


def test_model_test_local_matches_ray(results):
    """Deterministic episodes: the same records in this process as on the Ray actors."""
    out = results["root"] / "mt-local"
    rc = cli.main(
        [
            "evaluate",
            "model-test",
            "--runs",
            str(results["runs"]),
            "--episodes",
            str(EPISODES),
            "--max-steps",
            str(MAX_STEPS),
            "--seeds",
            "1",
            "--configs",
            "eb8",
            "--local",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    local = _rows(out / "episodes.csv")
    on_ray = [e for e in _rows(results["mt"] / "episodes.csv") if e["config"] == "eb8"]
    assert local == on_ray


def test_deploy_outputs(results):
    dp = results["dp"]
    summary = _rows(dp / "deploy_summary.csv")
    assert [(r["config"], r["mode"]) for r in summary] == [
        ("agnostic", "no-layer"),
        ("agnostic", "layer"),
        ("eb8", "no-layer"),
        ("eb8", "layer"),
    ]
    for r in summary:
        assert r["runs"] == "1" and r["episodes"] == str(EPISODES)
        assert {"violations_force", "violations_tank", "violations_flow", "drain_rate"} <= set(r)
    episodes = _rows(dp / "episodes.csv")
    assert {e["tank_mode"] for e in episodes} == {"monitor", "filter"}
    assert len(episodes) == 2 * 2 * EPISODES
    for name in ("deploy_outcomes.png", "energy_progress.png", "durations.png"):
        assert (dp / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    prog = _rows(dp / "energy_progress.csv")
    first = [p for p in prog if p["step"] == "0"]
    assert len(first) == 4 and all(float(p["energy_mean"]) == 6.0 for p in first)  # E_up 6 J
    hist = _rows(dp / "durations.csv")
    for config in ("agnostic", "eb8"):
        for mode in ("no-layer", "layer"):
            counts = [int(h["count"]) for h in hist if h["config"] == config and h["mode"] == mode]
            assert sum(counts) == EPISODES


def _set(path, match, column, value):
    rows = _rows(path)
    for r in rows:
        if all(r[k] == v for k, v in match.items()):
            r[column] = value
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _claim_row(text, n):
    return next(line for line in text.splitlines() if line.startswith(f"| {n} |"))


def test_report_numbers_come_from_the_csvs(results, tmp_path):
    import shutil

    mt, dp = tmp_path / "mt", tmp_path / "dp"
    shutil.copytree(results["mt"], mt)
    shutil.copytree(results["dp"], dp)
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    cols = ["config", "seeds", "successes_mean", "successes_sd"]
    with open(sweep / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for config, succ in (("agnostic", 10), ("eb4", 5), ("eb8", 8), ("eb8-ef7", 2)):
            w.writerow([config, 2, succ, 1.5])

    def seeds(successes: dict[str, float]) -> None:
        """trials.csv: two seeds per config, 0.5 either side of its mean."""
        with open(sweep / "trials.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["config", "seed", "successes"])
            for config, succ in successes.items():
                w.writerows([[config, 0, succ - 0.5], [config, 1, succ + 0.5]])

    seeds({"agnostic": 10, "eb4": 5, "eb8": 8, "eb8-ef7": 2})
    out = tmp_path / "docs" / "README.md"

    def build():
        assert (
            cli.main(
                [
                    "evaluate",
                    "report",
                    "--sweep",
                    str(sweep),
                    "--model-test",
                    str(mt),
                    "--deploy",
                    str(dp),
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
        return out.read_text()

    text = build()
    for section in ("## Training sweep", "## Model test", "## Deployment", "claims next to ours"):
        assert section in text
    assert "passive-rl evaluate deploy" in text  # the exact command, from run_info.json
    assert "| torch |" in text and "| mujoco |" in text and "| ray |" in text
    assert "](../dp/energy_progress.png)" in text
    assert "**holds**" in _claim_row(text, 4)  # 10 >= 8 >= 5, 8 >= 2

    _set(
        dp / "deploy_summary.csv",
        {"config": "agnostic", "mode": "no-layer"},
        "violations_flow",
        "7",
    )
    _set(dp / "deploy_summary.csv", {"config": "eb8", "mode": "layer"}, "violations_tank", "3")
    _set(mt / "model_test.csv", {"config": "eb8"}, "successes_mean", "42.5")
    eb8 = next(r for r in _rows(mt / "model_test.csv") if r["config"] == "eb8")
    _set(sweep / "summary.csv", {"config": "eb4"}, "successes_mean", "12")
    seeds({"agnostic": 10, "eb4": 12, "eb8": 8, "eb8-ef7": 2})
    text = build()
    row1, row2, row4 = _claim_row(text, 1), _claim_row(text, 2), _claim_row(text, 4)
    assert "**holds**" in row1 and "violated in 7 of 2 episodes" in row1
    assert "**does not hold**" in row2 and "eb8: 3 tank + 0 flow" in row2
    assert "**does not hold**" in row4 and "eb4 12.0 vs agnostic 10.0" in row4
    # The model-test row is read from the edited CSV: eb8 enforces force and tank, not flow.
    eb8_row = f"| eb8 | 1 | {eb8['force_violations']} | {eb8['tank_violations']} | - | 42.5 ± 0.0 |"
    model_test = text[text.index("## Model test") : text.index("## Deployment")]
    assert eb8_row in model_test.splitlines()


def test_report_without_inputs_says_not_tested(tmp_path):
    path = report.build_report(tmp_path / "README.md")
    text = path.read_text()
    for n in range(1, 5):
        assert "**not tested**" in _claim_row(text, n)


def test_tighter_order():
    assert report.tighter("eb8", "agnostic")
    assert report.tighter("eb4", "eb8")
    assert report.tighter("eb8-ef3", "eb8-ef7")
    assert report.tighter("eb8-ef7", "eb8")
    assert not report.tighter("eb8", "eb4")
    assert not report.tighter("eb10-ef3", "eb8")  # looser budget: not comparable
    assert not report.tighter("eb8", "eb8")


def test_evaluation_actor_records(runs_dir):
    from actors.evaluation import EPISODE_RECORD_FIELDS, EvaluationActor

    runs = runs_dir
    actor = EvaluationActor()
    ckpt = str(runs / "eb8" / "seed0" / "checkpoint")
    recs = actor.run_episodes(ckpt, "eb8", "monitor", 2, first_seed=5, max_steps=8)
    assert [r["seed"] for r in recs] == [5, 6]
    for r in recs:
        assert set(r) == set(EPISODE_RECORD_FIELDS)
        assert len(r["tank_energy"]) == r["steps"] + 1 and r["tank_energy"][0] == 8.0  # E_up
        assert r["energy_used"] == pytest.approx(8.0 - r["tank_energy"][-1])
        assert 0 < r["duration_s"] <= r["steps"] * 0.1 + 1e-9
    again = actor.evaluate(ckpt, "eb8", "monitor", [5, 6], max_steps=8)  # cached env and agent
    assert again == recs


def test_training_claim_needs_a_difference():
    rows = [{"config": c, "successes_mean": "3"} for c in ("agnostic", "eb8")]
    trials = [{"config": c, "successes": "3"} for c in ("agnostic", "eb8") for _ in range(3)]
    verdict, text = report.claim_training_cost({"sweep": rows, "trials": trials})
    assert verdict == report.FAILS and "P(agnostic > eb8) 0.5 [0.5, 0.5]" in text
    for t in trials[3:]:
        t["successes"] = "1"
    assert report.claim_training_cost({"sweep": rows, "trials": trials})[0] == report.HOLDS
    # Seeds that overlap leave it open.
    trials[0]["successes"] = "0"
    verdict = report.claim_training_cost({"sweep": rows, "trials": trials})[0]
    assert verdict == report.INCONCLUSIVE

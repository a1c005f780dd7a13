"""``passive-rl reproduce``: stage plan, dry run, resuming (no training here)."""

from __future__ import annotations

import csv

import pytest

from services import cli, reproduce
from training.evaluation import DEPLOY_COLUMNS

STAGES = ["offline", "sweep", "sweep-sac", "model-test", "deploy", "efficiency", "report"]


def _stage_lines(out: str) -> list[str]:
    return [line for line in out.splitlines() if line[:1].isdigit()]


def test_dry_run_prints_the_stages_in_order(tmp_path, capsys):
    out = tmp_path / "rep"
    assert (
        cli.main(
            [
                "reproduce",
                "--scale",
                "small",
                "--out",
                str(out),
                "--dry-run",
                "--estimate-seconds",
                "0",
            ]
        )
        == 0
    )
    lines = _stage_lines(capsys.readouterr().out)
    assert [line.split()[1] for line in lines] == STAGES
    assert all("(to run)" in line for line in lines)
    assert "passive-rl offline collect --transitions 40000" in lines[0]
    # Recovery RL (pre-trained on the offline data), then plain SAC as the comparison.
    assert "passive-rl sweep --configs agnostic,eb4,eb8,eb8-ef7 --seeds 0-2" in lines[1]
    assert "--pretrain-data" in lines[1] and "--learner" not in lines[1]
    assert "passive-rl sweep --configs agnostic,eb8 --seeds 0-2" in lines[2]
    assert "--learner sac" in lines[2] and "--pretrain-data" not in lines[2]
    assert "passive-rl evaluate model-test" in lines[3] and "--episodes 100" in lines[3]
    assert "passive-rl evaluate deploy" in lines[4] and "--episodes 40" in lines[4]
    assert "passive-rl evaluate efficiency" in lines[5] and "--configs agnostic,eb8" in lines[5]
    assert "passive-rl evaluate report" in lines[6] and "--comparison" in lines[6]
    assert lines[6].split("--comparison ")[1].split()[0].endswith("sweep-sac")
    assert lines[6].split("--efficiency ")[1].split()[0].endswith("efficiency")
    assert not out.exists()  # a dry run writes nothing

    assert (
        cli.main(
            [
                "reproduce",
                "--scale",
                "paper",
                "--out",
                str(out),
                "--dry-run",
                "--estimate-seconds",
                "0",
            ]
        )
        == 0
    )
    lines = _stage_lines(capsys.readouterr().out)
    assert [line.split()[1] for line in lines] == [st for st in STAGES if st != "sweep-sac"]
    assert "--transitions 40000" in lines[0] and "--seeds 0-9" in lines[1]
    assert "--episodes 100" in lines[2] and "--seeds 3" in lines[2]

    # The breadth: every config of the paper at 5 seeds, 35,000 steps where a config needs them.
    args = ["reproduce", "--scale", "breadth", "--out", str(out), "--dry-run"]
    assert cli.main([*args, "--estimate-seconds", "0"]) == 0
    lines = _stage_lines(capsys.readouterr().out)
    more = ["sweep-sac-data", "sweep-sac-lag", "sweep-sac-lag-data", "sweep-paper-faithful",
            "model-test-paper-faithful", "deploy-paper-faithful", "sweep-shaping-agnostic",
            "sweep-shaping-eb8", "efficiency-shaping"]  # fmt: skip
    assert [line.split()[1] for line in lines] == [*STAGES[:-1], *more, "report"]
    assert "--configs agnostic,eb4,eb6,eb8,eb10,eb8-ef3,eb8-ef5,eb8-ef7 --seeds 0-4" in lines[1]
    assert (
        "--env-steps-for eb4=35000,eb6=35000,eb8-ef3=35000,eb8-ef5=35000,eb8-ef7=35000"
        in (lines[1])
    )
    assert "--episodes 100" in lines[4] and "--seeds 5" in lines[4]  # the deployment
    by = {line.split()[1]: line for line in lines}
    # Plain SAC gets the offline data in its replay only where asked; SAC-Lagrangian runs at
    # its searched point.
    assert "--learner sac --pretrain-data" in by["sweep-sac-data"]
    assert "--pretrain-data" not in by["sweep-sac-lag"]
    assert "--lagrange-kp 2.0 --lagrange-ki 0.2 --cost-limit 0.02" in by["sweep-sac-lag-data"]
    assert "--pretrain-data" in by["sweep-sac-lag-data"]
    assert "--grid variant=paper-faithful --pretrain-data" in by["sweep-paper-faithful"]
    faithful_runs = out / "paper-faithful" / "sweep" / "paper-faithful"
    assert f"--runs {faithful_runs}" in by["model-test-paper-faithful"]
    # The 2 x 2: agnostic with eb8's energy cost, eb8 without it, then their efficiency runs.
    assert "--configs agnostic --seeds 0-4" in by["sweep-shaping-agnostic"]
    assert "--energy-cost 25 " in by["sweep-shaping-agnostic"]
    assert "--configs eb8 --seeds 0-4" in by["sweep-shaping-eb8"]
    assert "--energy-cost 0 " in by["sweep-shaping-eb8"]
    assert "sweep-shaping-agnostic," in by["efficiency-shaping"]
    report = by["report"]
    comparisons = report.split("--comparison ")[1].split()[0].split(",")
    assert [c.rsplit("/", 1)[1] for c in comparisons] == [
        "sweep-sac", "sweep-sac-data", "sweep-sac-lag", "sweep-sac-lag-data"
    ]  # fmt: skip
    assert f"--paper-faithful {out / 'paper-faithful'}" in report
    assert f"--shaping {out / 'efficiency'},{out / 'efficiency-shaping'}" in report


def test_the_peg_s_plan_trains_both_learners_on_its_own_data_and_reports_the_task(tmp_path, capsys):
    out = tmp_path / "peg"
    args = ["reproduce", "--task", "peg-in-hole", "--out", str(out), "--dry-run"]
    assert cli.main(args) == 0
    lines = _stage_lines(capsys.readouterr().out)
    names = ["offline", "sweep", "sweep-sac", "model-test", "deploy", "deploy-sac", "report"]
    assert [line.split()[1] for line in lines] == names
    assert "offline collect --task peg-in-hole --transitions 40000" in lines[0]
    assert "sweep --task peg-in-hole --configs agnostic,eb4,eb4-ef5 --seeds 0-2" in lines[1]
    assert "--pretrain-data" in lines[1] and "--learner" not in lines[1]
    assert "--learner sac" in lines[2] and "--configs agnostic,eb4" in lines[2]
    # Both learners' runs are evaluated: the model test reads all of OUT, the deployment
    # (one learner at a time) each sweep.
    assert f"--runs {out} " in lines[3]
    assert f"--runs {out / 'sweep'} " in lines[4] and f"--runs {out / 'sweep-sac'} " in lines[5]
    assert "evaluate report --task peg-in-hole" in lines[6]
    assert f"--sweep {out / 'sweep'},{out / 'sweep-sac'}" in lines[6]
    assert f"--deploy {out / 'deploy'},{out / 'deploy-sac'}" in lines[6]
    assert cli.main([*args[:-1], "--scale", "paper", "--dry-run"]) == 2
    assert "the peg-in-hole task has the scales ['small']" in capsys.readouterr().err


def _fake_outputs(out):
    """What the stages before the report leave behind (tiny CSVs)."""
    sz = reproduce.SCALES["small"]
    (out / "offline").mkdir(parents=True)
    (out / "offline" / "data.npz").write_bytes(b"x")
    sweep = out / "sweep"
    configs = str(sz["configs"]).split(",")
    for c in configs:
        for s in range(int(sz["seeds"])):
            (sweep / c / f"seed{s}").mkdir(parents=True)
            (sweep / c / f"seed{s}" / "trial.json").write_text("{}")
    for s in range(int(sz["seeds"])):
        for c in str(sz["comparison_configs"]).split(","):
            (out / "sweep-sac" / c / f"seed{s}").mkdir(parents=True)
            (out / "sweep-sac" / c / f"seed{s}" / "trial.json").write_text("{}")
    head = ["learner", "config", "seeds", "successes_mean", "successes_sd"]
    head.append("violations_per_success")
    with open(out / "sweep-sac" / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows([["sac", "agnostic", 3, 1, 1, 9.0], ["sac", "eb8", 3, 0, 0, ""]])
    with open(sweep / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for c, n in zip(configs, (9, 8, 7, 3), strict=True):
            w.writerow(["recovery-rl", c, 3, n, 1, 0.5])
    (out / "model-test").mkdir()
    (out / "model-test" / "model_test.csv").write_text("config\n")
    (out / "deploy").mkdir()
    with open(out / "deploy" / "deploy_summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=DEPLOY_COLUMNS, restval=0)
        w.writeheader()
        w.writerow(
            {
                "config": "agnostic",
                "mode": "no-layer",
                "runs": 2,
                "episodes": 40,
                "violations_tank": 1,
                "violations_flow": 5,
            }
        )
        w.writerow({"config": "agnostic", "mode": "layer", "runs": 2, "episodes": 40})
    (out / "efficiency").mkdir()
    (out / "efficiency" / "efficiency_claims.csv").write_text(
        "metric,config,budget,flow,seeds,baseline_seeds,p_lower,p_ci_low,p_ci_high,verdict\n"
        "commanded_power_w,eb8,6,-0.5,3,3,1,1,1,holds\n"
    )


def test_resume_skips_finished_stages_and_rebuilds_the_report(tmp_path, capsys):
    out = tmp_path / "rep"
    _fake_outputs(out)
    assert cli.main(["reproduce", "--out", str(out), "--dry-run", "--estimate-seconds", "0"]) == 0
    lines = _stage_lines(capsys.readouterr().out)
    assert all("done, skipped" in line for line in lines[:6])
    assert "(to run)" in lines[6]

    assert cli.main(["reproduce", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("outputs exist, skipped") == 6
    text = (out / "README.md").read_text()
    assert "passive-rl sweep --configs" in text  # commands.txt, quoted
    assert "violated in 5 of 40 episodes" in text
    # Recovery RL's violations per success next to plain SAC's (no success: "-").
    assert "agnostic: recovery-rl 0.50 against sac 9.00 violations per success (fewer)" in text
    assert "eb8: recovery-rl 0.50 against sac - violations per success (fewer)" in text
    assert (out / "commands.txt").read_text().splitlines()[0].startswith("passive-rl offline")


def test_stage_paths_are_absolute(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["reproduce", "--out", "rep", "--dry-run", "--estimate-seconds", "0"]) == 0
    lines = _stage_lines(capsys.readouterr().out)
    assert f"--out {tmp_path / 'rep' / 'offline'}" in lines[0]
    assert f"--runs {tmp_path / 'rep' / 'sweep'}" in lines[3]


def test_report_outside_out_reads_published_copies(tmp_path, capsys):
    """--report elsewhere: the light artefacts are copied next to it (no checkpoints), the
    report cites those copies, the trial settings and the stage wall times."""
    import json

    out, docs = tmp_path / "rep", tmp_path / "docs" / "results"
    _fake_outputs(out)
    marker = out / "sweep" / "eb8" / "seed1" / "trial.json"
    marker.write_text(json.dumps({"params": {"env_steps": 30000, "no_recovery": True}}))
    (marker.parent / "checkpoint").mkdir()
    (marker.parent / "checkpoint" / "weights.safetensors").write_bytes(b"w" * 100)
    times = [{"stage": "sweep", "start": 0, "end": 600, "seconds": 600.0, "rc": 0}]
    (out / "stage_times.json").write_text(json.dumps(times))
    (docs / "deploy").mkdir(parents=True)
    (docs / "deploy" / "stale.csv").write_text("old")

    report = docs / "README.md"
    assert cli.main(["reproduce", "--out", str(out), "--report", str(report)]) == 0
    assert (docs / "sweep" / "summary.csv").is_file()
    assert (docs / "sweep" / "eb8" / "seed1" / "trial.json").is_file()
    assert (docs / "deploy" / "deploy_summary.csv").is_file()
    assert not (docs / "deploy" / "stale.csv").exists()
    assert not any(docs.rglob("*.safetensors")) and not (docs / "offline").exists()
    text = report.read_text()
    assert "plain SAC" in text and "| env steps per trial | 30000 |" in text
    assert "| sweep | 10.0 |" in text
    cmds = (docs / "commands.txt").read_text().splitlines()
    assert f"--sweep {docs / 'sweep'}" in cmds[-1]


def test_run_stages_stops_at_the_first_failing_stage_and_records_its_time(tmp_path):
    """The plan runner of `training.reproduce`, with a stand-in for the command line."""
    import json

    from training.reproduce import Stage, run_stages

    plan = [
        Stage("offline", ["offline"], True),
        Stage("sweep", ["sweep"], False),
        Stage("model-test", ["evaluate", "model-test"], False),
        Stage("report", ["evaluate", "report"], False),
    ]
    ran: list[list[str]] = []

    def run_command(argv: list[str]) -> int:
        ran.append(argv)
        return 3 if argv[0] == "evaluate" else 0

    out = tmp_path / "rep"
    assert run_stages(plan, out, out / "README.md", run_command, lambda *_: None) == 3
    assert ran == [["sweep"], ["evaluate", "model-test"]]  # done skipped, none after a failure
    times = json.loads((out / "stage_times.json").read_text())
    assert [(t["stage"], t["rc"]) for t in times] == [("sweep", 0), ("model-test", 3)]
    assert (out / "commands.txt").read_text().splitlines()[0] == "passive-rl offline"


@pytest.mark.slow
def test_the_peg_s_experiment_runs_end_to_end_at_a_tiny_scale(tmp_path, monkeypatch, capsys):
    """Every stage of ``reproduce --task peg-in-hole`` for real (offline data, both learners'
    sweeps on Ray, model test, both deployments, the report), at a few dozen steps."""
    from training import reproduce as plan

    short = ["--warmup", "20", "--random-warmup", "20", "--max-steps", "15"]
    tiny = {
        **plan.TASK_SCALES["peg-in-hole"]["small"],
        "transitions": 300, "seeds": 1, "env_steps": 40, "episodes": 2, "deploy_episodes": 2,
        "test_seeds": 1, "pretrain_updates": 5, "train_args": short,
        "comparison_args": ["--learner", "sac", *short],
    }  # fmt: skip
    monkeypatch.setitem(plan.TASK_SCALES["peg-in-hole"], "small", tiny)
    out = tmp_path / "peg"
    import ray

    # One Ray for every stage, as on a cluster (each stage starting its own is tested by the
    # stages' own commands); it saves a Ray start per stage.
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False)
    try:
        assert cli.main(["reproduce", "--task", "peg-in-hole", "--out", str(out)]) == 0
    finally:
        if started:
            ray.shutdown()
    text = (out / "README.md").read_text()
    assert text.startswith("# PassivePegInHole-v0")
    for learner in ("recovery-rl", "sac"):
        for config in ("agnostic", "eb4"):
            assert f"| {learner} | {config} | 1 |" in text.split("## Model test")[1]
    deployment = text.split("## Deployment")[1]
    assert "| recovery-rl | eb4 |" in deployment and "| sac | eb4 |" in deployment
    assert "| recovery-rl | eb4 - agnostic |" in text and "| sac | eb4 - agnostic |" in text
    assert "passive-rl offline collect --task peg-in-hole" in text  # the commands, quoted


def test_publish_copies_the_breadth_s_further_rows(tmp_path):
    from training.reproduce import SCALES, publish, report_inputs

    out, dest = tmp_path / "rep", tmp_path / "docs"
    files = ["paper-faithful/model-test/model_test_runs.csv",
             "efficiency-shaping/efficiency_runs.csv", "sweep-sac-lag-data/summary.csv",
             "sweep-shaping-eb8/trials.csv"]  # fmt: skip
    for f in files:
        (out / f).parent.mkdir(parents=True, exist_ok=True)
        (out / f).write_text("x\n")
    heavy = out / "sweep-sac-lag-data" / "eb8" / "seed0" / "checkpoint" / "meta.json"
    heavy.parent.mkdir(parents=True)
    heavy.write_text("{}")
    inputs = report_inputs(SCALES["breadth"])
    assert "paper-faithful/deploy" in inputs and "efficiency-shaping" in inputs
    publish(out, dest, lambda *_: None, inputs)
    assert all((dest / f).is_file() for f in files)
    assert not (dest / "sweep-sac-lag-data" / "eb8").exists()
    # The small scale reads none of them.
    assert "efficiency-shaping" not in report_inputs(SCALES["small"])

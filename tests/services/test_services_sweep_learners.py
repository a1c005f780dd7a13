"""``passive-rl sweep --learners``: several learners in one sweep, end to end on a local Ray
(in-process through services.cli.main), then resumed, evaluated and reported."""

from __future__ import annotations

import csv
import json

import pytest

from services import cli
from training import sweeps
from training.rundir import CHECKPOINT_DIR, MARKER_FILE, METRICS_FILE

LEARNERS = ("recovery-rl", "sac-lag")


@pytest.fixture(autouse=True)
def _no_cluster(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of its own


def _sweep(out):
    argv = ["sweep", "--learners", ",".join(LEARNERS), "--configs", "agnostic", "--seeds", "0"]
    argv += ["--env-steps", "60", "--warmup", "30", "--max-steps", "30"]
    argv += ["--pretrain-transitions", "600", "--pretrain-updates", "5", "--eval-every", "0"]
    return cli.main([*argv, "--rerun", "none", "--out", str(out)])


@pytest.mark.slow
def test_two_learners_in_one_sweep_then_resume(tmp_path, capsys):
    import ray

    from learner import load_checkpoint

    out = tmp_path / "sweep"
    ray.init(num_cpus=2, include_dashboard=False)  # the sweep uses it as is
    try:
        assert _sweep(out) == 0
    finally:
        ray.shutdown()
    captured = capsys.readouterr()
    assert "sweep 2 learners x 1 configs x 1 seeds = 2 trials" in captured.err
    assert "0 finished (skipped), 2 to run" in captured.err
    # Offline data once, for Recovery RL only.
    assert captured.err.count("collecting 600 offline transitions") == 1
    assert "recovery-rl/agnostic seed 0" in captured.err
    assert "sac-lag/agnostic seed 0" in captured.err

    assert not (out / "agnostic").exists()  # no single-learner layout next to it
    for name in LEARNERS:
        d = out / name / "agnostic" / "seed0"
        marker = json.loads((d / MARKER_FILE).read_text())
        assert marker["learner"] == name and marker["params"]["learner"] == name
        assert marker["env_steps_done"] == 60
        _, meta = load_checkpoint(d / CHECKPOINT_DIR)
        assert meta["extra"]["run"]["learner"] == name
        pretrain = meta["extra"]["run"]["pretrain"]
        if name == "recovery-rl":
            assert pretrain["data"] == str(out / "offline")
        else:
            assert pretrain is None
        rows = [json.loads(line) for line in (d / METRICS_FILE).read_text().splitlines()]
        energy = [r["energy_used"] for r in rows if r["kind"] == "episode"]
        assert marker["energy_per_episode"] == pytest.approx(sum(energy) / len(energy))

    with open(out / "summary.csv", newline="") as f:
        reader = csv.DictReader(f)
        table = list(reader)
    assert reader.fieldnames == sweeps.summary_columns()
    assert [(r["learner"], r["config"]) for r in table] == [(n, "agnostic") for n in LEARNERS]
    for r in table:
        marker = json.loads((out / r["learner"] / "agnostic" / "seed0" / MARKER_FILE).read_text())
        assert float(r["successes_mean"]) == marker["successes"]
        assert float(r["energy_per_episode_mean"]) == pytest.approx(marker["energy_per_episode"])
        if marker["successes"]:
            assert float(r["violations_per_success"]) == pytest.approx(
                marker["terminal_violations"] / marker["successes"], rel=1e-5
            )
        else:
            assert r["violations_per_success"] == ""
    trials = (out / "trials.csv").read_text().splitlines()
    assert len(trials) == 3 and trials[0].startswith("learner,variant,config,seed,")
    md = (out / "summary.md").read_text()
    assert "| recovery-rl | agnostic | 1 |" in md and "| sac-lag | agnostic | 1 |" in md
    assert "violations per success" in md and "energy drain per episode [J]" in md
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # Resumed: both trials are finished, nothing runs (no Ray, no offline collection).
    before = {n: (out / n / "agnostic" / "seed0" / METRICS_FILE).read_text() for n in LEARNERS}
    (out / "summary.csv").unlink()
    assert _sweep(out) == 0
    assert not ray.is_initialized()
    err = capsys.readouterr().err
    assert "2 finished (skipped), 0 to run" in err and "collecting" not in err
    for n, text in before.items():
        assert (out / n / "agnostic" / "seed0" / METRICS_FILE).read_text() == text
    assert (out / "summary.csv").is_file()

    # The model test tells the learners apart; deploy wants one learner's runs.
    mt = tmp_path / "mt"
    argv = ["evaluate", "model-test", "--runs", str(out), "--episodes", "1", "--max-steps", "5"]
    assert cli.main([*argv, "--local", "--out", str(mt)]) == 0
    with open(mt / "model_test.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["learner"], r["config"]) for r in rows] == [(n, "agnostic") for n in LEARNERS]
    assert "| agnostic | sac-lag | 1 |" in (mt / "model_test.md").read_text()
    argv[1] = "deploy"
    assert cli.main([*argv, "--local", "--out", str(tmp_path / "dp")]) == 2
    assert "runs of several learners (recovery-rl, sac-lag)" in capsys.readouterr().err

    # The report puts them side by side.
    report = tmp_path / "README.md"
    argv = ["evaluate", "report", "--sweep", str(out), "--model-test", str(mt)]
    assert cli.main([*argv, "--out", str(report)]) == 0
    text = report.read_text()
    assert "The learners side by side (recovery-rl, sac-lag)" in text
    assert "| agent (recovery-rl) | Recovery RL" in text
    assert "| agent (sac-lag) | SAC-Lagrangian" in text
    assert "| agnostic | sac-lag | 1 |" in text


def test_bad_learner_exit_2(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--learners", "recovery-rl,ppo", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "passive-rl sweep: error: --learners" in err
    assert "'ppo' is not a learner; allowed: recovery-rl, sac-lag, sac" in err
    assert cli.main(["sweep", "--learners", "sac,sac-lag", "--no-recovery", "--out", str(out)]) == 2
    err = capsys.readouterr().err  # --no-recovery is read as --learner sac
    assert "--no-recovery is deprecated" in err and "cannot be combined with --learner sac" in err
    assert not out.exists()

"""``passive-rl sweep`` end to end (in-process through services.cli.main, local Ray)."""

from __future__ import annotations

import csv
import json

import pytest

from services import cli
from training import sweep_plan
from training import sweeps as sweep
from training.rundir import CHECKPOINT_DIR, MARKER_FILE, METRICS_FILE


@pytest.fixture(autouse=True)
def _no_cluster(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of its own


def _sweep(out, *extra):
    return cli.main(
        [
            "sweep",
            "--configs",
            "agnostic,eb8",
            "--seeds",
            "0",
            "--env-steps",
            "150",
            "--warmup",
            "100",
            "--max-steps",
            "60",
            "--pretrain-data",
            "none",
            "--eval-every",
            "0",
            "--out",
            str(out),
            *extra,
        ]
    )


@pytest.mark.slow
def test_sweep_end_to_end_then_skips_finished(tmp_path, capsys):
    import ray

    out = tmp_path / "sweep"
    ray.init(num_cpus=2, include_dashboard=False)  # the sweep uses it as is
    try:
        assert _sweep(out) == 0
    finally:
        ray.shutdown()
    captured = capsys.readouterr()
    assert "2 to run" in captured.err

    for config in ("agnostic", "eb8"):
        d = out / config / "seed0"
        assert (d / CHECKPOINT_DIR / "meta.json").is_file()
        rows = [json.loads(line) for line in (d / METRICS_FILE).read_text().splitlines()]
        assert rows and all(r["kind"] == "episode" for r in rows)
        marker = json.loads((d / MARKER_FILE).read_text())
        assert marker["config"] == config and marker["seed"] == 0
        assert marker["env_steps_done"] == 150 and marker["updates"] == 50
        assert marker["episodes"] == len(rows)
        # The trial's TensorBoard event files, as a lone run's (tensorboard --logdir OUT).
        assert list((d / "tensorboard").glob("events.out.tfevents.*"))

    with open(out / "summary.csv", newline="") as f:
        reader = csv.DictReader(f)
        table = list(reader)
        assert reader.fieldnames == sweep.summary_columns()
    assert [r["config"] for r in table] == ["agnostic", "eb8"]
    for name in ("successes", "violations_force", "violations_tank", "violations_flow"):
        assert f"{name}_mean" in reader.fieldnames and f"{name}_sd" in reader.fieldnames
    assert "success_violation_ratio_mean" in reader.fieldnames
    for r in table:
        assert r["seeds"] == "1" and float(r["successes_sd"]) == 0.0
        marker = json.loads((out / r["config"] / "seed0" / MARKER_FILE).read_text())
        assert float(r["successes_mean"]) == marker["successes"]
        assert float(r["violations_flow_mean"]) == marker["violations_flow"]

    md = (out / "summary.md").read_text()
    assert "| agnostic | 1 |" in md and "| eb8 | 1 |" in md
    assert "success / violation ratio" in md
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((out / "trials.csv").read_text().splitlines()) == 1 + 2

    # Second invocation: every trial is finished, nothing runs (no Ray needed).
    before = {c: (out / c / "seed0" / METRICS_FILE).read_text() for c in ("agnostic", "eb8")}
    (out / "summary.csv").unlink()
    assert _sweep(out) == 0
    assert not ray.is_initialized()
    assert "2 finished (skipped), 0 to run" in capsys.readouterr().err
    for c, text in before.items():
        assert (out / c / "seed0" / METRICS_FILE).read_text() == text
    assert (out / "summary.csv").is_file()

    # A finished checkpoint without its marker counts as finished too.
    (out / "eb8" / "seed0" / MARKER_FILE).unlink()
    assert _sweep(out) == 0
    assert "2 finished (skipped), 0 to run" in capsys.readouterr().err
    assert (out / "eb8" / "seed0" / MARKER_FILE).is_file()

    # Other trial parameters in the same directory: an error before any work.
    assert _sweep(out, "--fragment", "25") == 2
    assert "fragment" in capsys.readouterr().err
    assert _sweep(out, "--env-steps", "100") == 2


@pytest.mark.parametrize(
    "seeds", ["3-1", "a", "0,,2", "-1", "0-2,2", "", "1-"], ids=lambda s: repr(s)
)
def test_bad_seeds_exit_2(tmp_path, capsys, seeds):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--seeds", seeds, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "passive-rl sweep: error: --seeds" in err
    assert not out.exists()


def test_bad_configs_exit_2(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--configs", "agnostic,nope", "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err
    assert cli.main(["sweep", "--configs", "eb8,eb8", "--out", str(out)]) == 2
    assert cli.main(["sweep", "--actors-per-trial", "0", "--out", str(out)]) == 2
    assert not out.exists()


def test_parse_seeds():
    assert sweep.parse_seeds("0-9") == list(range(10))
    assert sweep.parse_seeds("0,3,5") == [0, 3, 5]
    assert sweep.parse_seeds(" 0-2, 7 ") == [0, 1, 2, 7]
    assert sweep.parse_seeds("4") == [4]


def test_every_train_option_reaches_the_trials(tmp_path):
    """The sweep takes train's own training options and hands each trial exactly those."""
    from services.cli import build_parser
    from training import TrainConfig
    from training.options import from_namespace

    def trial_of(argv):
        args = build_parser().parse_args(["sweep", "--out", str(tmp_path), *argv])
        sc = from_namespace(sweep.SweepConfig, args, trial=from_namespace(TrainConfig, args))
        return sweep_plan._trial_config(sc, "eb8", 3, tmp_path / "eb8" / "seed3", resume=False)

    given = ["--no-recovery", "--eps-risk", "0.5", "--risk-state", "wrench+position"]
    given += ["--updates-per-step", "0.5", "--random-warmup", "7", "--reward", "distance"]
    cfg = trial_of(given)
    assert (cfg.config, cfg.seed, cfg.learner, cfg.eps_risk) == ("eb8", 3, "sac", 0.5)
    assert (cfg.risk_state, cfg.updates_per_step, cfg.random_warmup) == ("wrench+position", 0.5, 7)
    assert cfg.reward == "distance" and cfg.resume is None and not cfg.progress
    # Every training option of train is a sweep option with train's default.
    default = trial_of([])
    for f in TrainConfig.fields_with_role("train", "output"):
        if f.name != "rerun":  # each trial records into its own directory or not at all
            assert getattr(default, f.name) == f.default, f.name
    train_flags = {a.dest for a in build_parser()._subparsers._group_actions[0].choices[
        "train"]._actions}  # fmt: skip
    sweep_flags = {a.dest for a in build_parser()._subparsers._group_actions[0].choices[
        "sweep"]._actions}  # fmt: skip
    assert {f.name for f in TrainConfig.fields_with_role("train", "output")} <= (
        train_flags & sweep_flags
    )


@pytest.mark.slow
def test_a_sweep_is_a_library_call(tmp_path):
    """A Python script runs a sweep of `train` without the command line."""
    import ray

    from training import SweepConfig, TrainConfig, sweep

    trial = TrainConfig(warmup=20, max_steps=20, pretrain_data="none", learner="sac")
    sc = SweepConfig(configs="agnostic", seeds="0-1", env_steps=40, out=str(tmp_path / "s"),
                     trial=trial)  # fmt: skip
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        result = sweep(sc)
    finally:
        ray.shutdown()
    assert not result.failures and len(result.trials) == 2
    assert [r["config"] for r in result.rows] == ["agnostic"] and result.rows[0]["seeds"] == 2
    for t in result.trials:
        assert t.record["env_steps_done"] == 40 and t.record["updates"] == 20
        assert t.record["params"]["learner"] == "sac" and t.record["learner"] == "sac"


@pytest.mark.slow
def test_recovery_rl_trials_share_one_offline_data_set(tmp_path, capsys):
    """Without --pretrain-data, Recovery RL trials pre-train on one data set collected once
    into OUT/offline."""
    out = tmp_path / "sweep"
    argv = ["sweep", "--configs", "agnostic,eb8", "--seeds", "0", "--env-steps", "60"]
    argv += ["--warmup", "30", "--max-steps", "30", "--pretrain-transitions", "600"]
    argv += ["--pretrain-updates", "5", "--rerun", "none", "--out", str(out)]
    assert cli.main(argv) == 0
    assert capsys.readouterr().err.count("collecting 600 offline transitions") == 1
    from learner import load_checkpoint

    for config in ("agnostic", "eb8"):
        _, meta = load_checkpoint(out / config / "seed0" / CHECKPOINT_DIR)
        assert meta["extra"]["run"]["pretrain"]["data"] == str(out / "offline")
        assert not (out / config / "seed0" / "training.rrd").exists()  # --rerun none


@pytest.mark.slow
def test_a_grid_sweep_end_to_end(tmp_path, capsys):
    import ray

    out = tmp_path / "grid"
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        assert _sweep(out, "--grid", "eps_risk=0.5,0.8") == 0
    finally:
        ray.shutdown()
    assert "2 grid points x 2 configs x 1 seeds = 4 trials" in capsys.readouterr().err
    for point in ("eps_risk=0.5", "eps_risk=0.8"):
        for config in ("agnostic", "eb8"):
            marker = json.loads((out / point / config / "seed0" / MARKER_FILE).read_text())
            assert marker["params"]["eps_risk"] == float(point.split("=")[1])
            assert marker["env_steps_done"] == 150
    with open(out / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [(r["variant"], r["config"]) for r in table] == [
        ("eps_risk=0.5", "agnostic"), ("eps_risk=0.8", "agnostic"),
        ("eps_risk=0.5", "eb8"), ("eps_risk=0.8", "eb8"),
    ]  # fmt: skip
    md = (out / "summary.md").read_text()
    assert "| recovery-rl eps_risk=0.5 | agnostic | 1 |" in md
    assert "P(first > second)" in md  # the grid points compared, two by two


@pytest.mark.slow
def test_a_recorded_sweep_gives_every_seed_of_a_group_its_own_recording(tmp_path, capsys):
    """--record: each trial's seed records its traced episodes to its own training.rrd, which
    the early/late tank-energy figure reads."""
    out = tmp_path / "rec"
    argv = ["sweep", "--configs", "eb8", "--seeds", "0-1", "--env-steps", "80", "--warmup",
            "40", "--random-warmup", "40", "--max-steps", "20", "--fragment", "20",
            "--trace-every", "1", "--learner", "sac", "--record", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    for seed in (0, 1):
        assert (out / "eb8" / f"seed{seed}" / "training.rrd").stat().st_size > 0
    png = tmp_path / "energy.png"
    run = out / "eb8" / "seed1"
    assert cli.main(["evaluate", "training-energy", "--run", str(run), "--out", str(png)]) == 0
    assert png.stat().st_size > 0
    with pytest.raises(ValueError, match="a sweep records with --record"):
        from training import SweepConfig, TrainConfig

        SweepConfig(trial=TrainConfig(rerun="save:x.rrd")).validate()

"""The report of a task other than the maze (``evaluate report --task``), from small CSVs
written as the model test, the deployment and the sweep write them."""

from __future__ import annotations

import pytest

from services import cli
from training.eval_episodes import RUN_COLUMNS
from training.eval_files import write_csv


def _run(learner, config, seed, mode, successes, energy, force, steps=5.0):
    return {
        "learner": learner, "config": config, "seed": seed, "mode": mode, "episodes": 100,
        "successes": successes, "violations_force": 0, "violations_tank": 0,
        "violations_flow": 0, "mean_steps": steps, "mean_duration_s": steps / 10,
        "mean_energy_used": energy, "drain_rate": 0.4, "mean_peak_force_n": force,
        "run_dir": f"runs/{config}/seed{seed}",
    }  # fmt: skip


def _write(tmp_path, with_force=True):
    mt, dp = tmp_path / "model-test", tmp_path / "deploy"
    mt.mkdir()
    dp.mkdir()
    rows = [_run("recovery-rl", "agnostic", s, "model-test", 100, 0.30 + 0.01 * s, 20.0 + s)
            for s in range(3)]  # fmt: skip
    rows += [_run("recovery-rl", "eb4", s, "model-test", 99, 0.18 + 0.01 * s, 12.0 + s)
             for s in range(3)]  # fmt: skip
    columns = RUN_COLUMNS if with_force else [c for c in RUN_COLUMNS if "peak" not in c]
    write_csv(mt / "model_test_runs.csv", columns, rows)
    deploy = [_run("recovery-rl", "eb4", s, m, k, 0.2, 10.0)
              for s in range(3) for m, k in (("layer", 100), ("no-layer", 0))]  # fmt: skip
    write_csv(dp / "deploy_runs.csv", columns, deploy)
    info = {"arguments": {"budget": 6.0, "flow": -0.5}}
    (dp / "run_info.json").write_text(__import__("json").dumps(info))
    return mt, dp


def test_the_report_compares_aware_with_agnostic_per_seed_with_intervals(tmp_path, capsys):
    mt, dp = _write(tmp_path)
    out = tmp_path / "README.md"
    args = ["evaluate", "report", "--task", "peg-in-hole", "--model-test", str(mt)]
    assert cli.main([*args, "--deploy", str(dp), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# PassivePegInHole-v0")
    assert "| recovery-rl | eb4 | 3 | 99, 99, 99 | 297/300 [0.971, 0.997] |" in text
    # eb4 minus agnostic: 0.12 J and 8 N less, the seeds resampled within each config.
    assert "| recovery-rl | eb4 - agnostic | -0.12 [-0.133, -0.107] | -8 [-9.33, -6.67] |" in text
    assert "| recovery-rl | eb4 | 3 | 300/300 [0.987, 1.000] | 10 ± 0 | 0/300" in text
    assert "(E_up 6.0 J, flow limit -0.5 W)" in text
    assert "paper" not in text.split("## Model test")[1].lower()  # no paper claims here


def test_older_csvs_without_the_peak_force_say_so(tmp_path):
    mt, dp = _write(tmp_path, with_force=False)
    from training.task_report import task_report_markdown

    text = "\n".join(task_report_markdown("peg-in-hole", [], [mt], [dp]))
    assert "not recorded" in text and "-0.12 [-0.133, -0.107]" in text


def test_an_unknown_task_is_named(tmp_path):
    from training.task_report import task_report_markdown

    with pytest.raises(ValueError, match="cube"):
        task_report_markdown("cube", [], [], [])


def test_two_sweeps_of_one_learner_stay_apart(tmp_path):
    """Plain SAC with and without offline data: the same learner and configs, told apart by
    their sweeps (the runs' directories), each compared with its own agnostic."""
    from training.task_report import task_report_markdown

    mt = tmp_path / "model-test"
    mt.mkdir()
    rows = []
    for sweep, found in (("sweep-sac", 0), ("sweep-sac-offline", 90)):
        for config, energy in (("agnostic", 0.4), ("eb4", 0.2)):
            for s in range(2):
                r = _run("sac", config, s, "model-test", found, energy + 0.01 * s, 10.0)
                rows.append({**r, "run_dir": f"runs/peg/{sweep}/{config}/seed{s}"})
    write_csv(mt / "model_test_runs.csv", RUN_COLUMNS, rows)
    text = "\n".join(task_report_markdown("peg-in-hole", [], [mt], []))
    assert "| sac | eb4 | 2 | 0, 0 |" in text  # the sweep named as its learner: no suffix
    assert "| sac (sac-offline) | eb4 | 2 | 90, 90 |" in text
    assert "| sac (sac-offline) | eb4 - agnostic | -0.2" in text

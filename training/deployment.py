"""The deployment experiment: every run without the passivity layer (tank ``monitor``) and with
it (tank ``filter``) under the deployment constraints (`deploy_config`); writes
``deploy_summary.csv`` / ``.md``, ``deploy_runs.csv``, ``energy_progress.csv``,
``durations.csv``, ``episodes.csv`` and their figures (`plot_deploy`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from maze.config import config_order
from training.deployment_figures import plot_deploy
from training.deployment_tables import (
    DEPLOY_COLUMNS,
    MODES,
    deploy_markdown,
    deploy_summary,
    duration_histogram,
    energy_progress,
)
from training.eval_episodes import (
    EPISODE_COLUMNS,
    RUN_COLUMNS,
    episode_rows,
    episode_seeds,
    job,
    run_jobs,
    run_row,
)
from training.eval_files import read_csv, write_csv
from training.eval_runs import Run


def deploy(
    runs: list[Run],
    out: Path,
    episodes: int,
    env_config: dict[str, Any],
    max_steps: int = 200,
    bins: int = 20,
    workers: int = 0,
    local: bool = False,
) -> list[str]:
    """Each run in every mode of MODES under `env_config` (`deploy_config`) for `episodes`
    episodes; writes the deployment files and figures (module docstring) to `out`. Returns the
    Markdown table's lines."""
    seeds = episode_seeds(episodes)
    keys = [(r, mode) for r in runs for mode in MODES]
    jobs = [job(r, env_config, MODES[mode], seeds, max_steps) for r, mode in keys]
    results = run_jobs(jobs, workers, local)

    episode_table, run_rows, traces = [], [], []
    for (run, mode), recs in zip(keys, results, strict=True):
        episode_table += episode_rows(run, mode, MODES[mode], recs)
        run_rows.append(run_row(run, mode, recs))
        traces += [(run.config, mode, r["tank_energy"]) for r in recs]
    configs = config_order(r.config for r in runs)
    summary = deploy_summary(run_rows, configs)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episode_table)
    write_csv(out / "deploy_runs.csv", RUN_COLUMNS, run_rows)
    write_csv(out / "deploy_summary.csv", DEPLOY_COLUMNS, summary)

    step_s = 100 * _tick_dt()  # the actors run the env's default 100 ticks per step
    write_csv(
        out / "energy_progress.csv",
        ("config", "mode", "step", "time_s", "episodes", "energy_mean", "energy_sd"),
        energy_progress(traces, configs, step_s),
    )
    write_csv(
        out / "durations.csv",
        ("config", "mode", "bin_lo", "bin_hi", "count"),
        duration_histogram(episode_table, configs, bins),
    )
    md = deploy_markdown(read_csv(out / "deploy_summary.csv"), env_config)
    (out / "deploy_summary.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    plot_deploy(out)
    return md


def _tick_dt() -> float:
    from maze.scene import build_scene

    return float(build_scene().model.opt.timestep)

"""The model test (the paper's Table 3): every run under its own training constraint settings
(its config, tank ``monitor``); writes ``model_test.csv`` / ``.md`` (one row per learner and
config), ``model_test_runs.csv`` and ``episodes.csv``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from maze.config import VIOLATION_TYPES, ExperimentConfig, config_order
from training.config import learner_name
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
from training.stats import markdown_table, mean_sd

#: ``model_test.csv``: one row per config (the paper's Table 3).
MODEL_TEST_COLUMNS = (
    "learner",
    "config",
    "seeds",
    "seed_list",
    "episodes_per_seed",
    *(f"{k}_violations" for k in VIOLATION_TYPES),
    *(f"{k}_measured" for k in VIOLATION_TYPES),
    "successes_mean",
    "successes_sd",
)


def model_test(
    runs: list[Run],
    out: Path,
    episodes: int,
    max_steps: int = 200,
    workers: int = 0,
    local: bool = False,
) -> list[str]:
    """Each run under its own training constraints (its config, tank ``monitor``) for
    `episodes` episodes; writes ``episodes.csv``, ``model_test_runs.csv``, ``model_test.csv``
    and ``model_test.md`` to `out`. Returns the Markdown table's lines."""
    seeds = episode_seeds(episodes)
    jobs = [job(r, r.config, "monitor", seeds, max_steps) for r in runs]
    results = run_jobs(jobs, workers, local)

    episode_table = []
    run_rows = []
    for run, recs in zip(runs, results, strict=True):
        episode_table += episode_rows(run, "model-test", "monitor", recs)
        run_rows.append(run_row(run, "model-test", recs))
    rows = model_test_table(run_rows, episodes)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episode_table)
    write_csv(out / "model_test_runs.csv", RUN_COLUMNS, run_rows)
    write_csv(out / "model_test.csv", MODEL_TEST_COLUMNS, rows)
    # The Markdown is made from the CSV as written, so it shows exactly what the report reads.
    md = model_test_markdown(read_csv(out / "model_test.csv"))
    (out / "model_test.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return md


def model_test_table(run_rows: list[dict[str, Any]], episodes: int) -> list[dict[str, Any]]:
    """MODEL_TEST_COLUMNS rows, one per config and learner: violations summed over its runs
    (``-`` where the config does not enforce the constraint), successes mean and sd over runs."""
    rows = []
    learners = list(dict.fromkeys(learner_name(r) for r in run_rows))
    pairs = [
        (config, n)
        for config in config_order(r["config"] for r in run_rows)
        for n in learners
        if any(r["config"] == config and learner_name(r) == n for r in run_rows)
    ]
    for config, learner in pairs:
        mine = [r for r in run_rows if r["config"] == config and learner_name(r) == learner]
        enforced = ExperimentConfig.parse(config).enforce
        mean, sd = mean_sd([r["successes"] for r in mine])
        row: dict[str, Any] = {
            "learner": learner,
            "config": config,
            "seeds": len(mine),
            "seed_list": " ".join(str(r["seed"]) for r in mine),
            "episodes_per_seed": episodes,
            "successes_mean": mean,
            "successes_sd": sd,
        }
        for k in VIOLATION_TYPES:
            n = sum(r[f"violations_{k}"] for r in mine)
            row[f"{k}_measured"] = n
            row[f"{k}_violations"] = n if k in enforced else "-"
        rows.append(row)
    return rows


def model_test_markdown(rows: list[dict[str, str]]) -> list[str]:
    """Table 3 of the paper from model_test.csv rows."""
    if not rows:
        return ["(no model-test rows)"]
    eps = rows[0]["episodes_per_seed"]
    head = [
        f"Model test: {eps} episodes per seed under each run's training constraints; "
        "violations summed over seeds ('-': not enforced), successes mean ± sd over seeds.",
        "",
    ]
    # The learner column only where the runs are of several learners (a sweep of --learners).
    several = len({learner_name(r) for r in rows}) > 1
    body = [
        (
            r["config"],
            *([learner_name(r)] if several else []),
            r["seeds"],
            *(r[f"{k}_violations"] for k in VIOLATION_TYPES),
            f"{float(r['successes_mean']):.1f} ± {float(r['successes_sd']):.1f}",
        )
        for r in rows
    ]
    header = ["run", *(["learner"] if several else []), "seeds"]
    header += ["force viol.", "tank viol.", "flow viol.", "successes (mean ± sd)"]
    return head + markdown_table(header, body)

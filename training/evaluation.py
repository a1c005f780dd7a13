"""The paper's model tests and deployment experiments on saved runs, as a library.

`passive-rl evaluate` (services/evaluate.py) is the command line over this module; the report
(`training.report`) reads the CSV files written here.

* Runs (`find_runs`): every directory under a root with a ``checkpoint/meta.json`` (the
  ``train`` / ``sweep`` layout). Its config and seed are the checkpoint's
  ``extra.run.env_config`` / ``extra.run.seed``, else parsed from the path (``<config>/seed<k>``
  as ``sweep`` writes, or ``<config>-s<k>`` as ``train`` does by default); its learner
  (recovery-rl, sac-lag, sac) is ``extra.run.learner``, else read from the agent config.
  A sweep of several learners (``OUT/<learner>/<config>/seed<k>``) gives runs of each.
* Episodes (`run_jobs`): deterministic Recovery RL action selection
  (`actors.evaluation.EvaluationActor`), env reset seeds ``EPISODE_SEED_BASE + i`` for episode i,
  the same for every model and mode, in requests of at most CHUNK episodes spread over Ray
  actors or run in this process.
* `model_test`: every run under its own training constraint settings (its config, tank
  ``monitor``); writes ``model_test.csv`` / ``.md`` (the paper's Table 3, one row per learner
  and config), ``model_test_runs.csv`` and ``episodes.csv``.
* `deploy`: every run without the passivity layer (tank ``monitor``) and with it (tank
  ``filter``) under the deployment constraints (`deploy_config`); writes ``deploy_summary.csv``
  / ``.md``, ``deploy_runs.csv``, ``energy_progress.csv``, ``durations.csv``, ``episodes.csv``
  and their figures (`plot_deploy`).

Modules: `training.eval_runs` (the runs), `training.eval_episodes` (the episodes and their
rows), `training.eval_files` (CSV and ``run_info.json``), `training.model_test`,
`training.deployment` with its tables (`training.deployment_tables`) and figures
(`training.deployment_figures`). This module keeps their public names in one place.
"""

from __future__ import annotations

from training.deployment import deploy
from training.deployment_figures import plot_deploy
from training.deployment_tables import (
    DEPLOY_COLUMNS,
    MODES,
    deploy_config,
    deploy_markdown,
    deploy_summary,
    duration_histogram,
    energy_progress,
)
from training.eval_episodes import (
    CHUNK,
    EPISODE_COLUMNS,
    EPISODE_SEED_BASE,
    RUN_COLUMNS,
    episode_rows,
    episode_seeds,
    run_jobs,
    run_row,
)
from training.eval_files import RUN_INFO, read_csv, versions, write_csv, write_run_info
from training.eval_runs import Run, find_runs, learners_of, select_runs
from training.model_test import (
    MODEL_TEST_COLUMNS,
    model_test,
    model_test_markdown,
    model_test_table,
)

__all__ = [
    "CHUNK",
    "DEPLOY_COLUMNS",
    "EPISODE_COLUMNS",
    "EPISODE_SEED_BASE",
    "MODEL_TEST_COLUMNS",
    "MODES",
    "RUN_COLUMNS",
    "RUN_INFO",
    "Run",
    "deploy",
    "deploy_config",
    "deploy_markdown",
    "deploy_summary",
    "duration_histogram",
    "energy_progress",
    "episode_rows",
    "episode_seeds",
    "find_runs",
    "learners_of",
    "model_test",
    "model_test_markdown",
    "model_test_table",
    "plot_deploy",
    "read_csv",
    "run_jobs",
    "run_row",
    "select_runs",
    "versions",
    "write_csv",
    "write_run_info",
]

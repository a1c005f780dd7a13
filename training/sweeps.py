"""`sweep(SweepConfig) -> SweepResult`: every (config, seed) trial of `train` on Ray, one table.

* Learners: one (``trial.learner``, the default), or several side by side (``learners``, e.g.
  ``recovery-rl,sac-lag,sac``): then every (learner, config, seed) is a trial, with the learner
  set in its `TrainConfig`.
* Trials: the seeds of one learner and config, up to ``seeds_per_learner``, are ONE Ray Tune
  trial that calls `training.train_group` (nothing of the training loop is duplicated here),
  inside its own placement group of ``actors + 1`` one-CPU bundles (on a cluster with GPUs: one
  bundle of ``actors + 1`` CPUs and a GPU, for the GPU learner) that captures the trial's
  rollout actors and learner, so a trial never competes with another for its CPUs. At most
  ``floor(CPUs / (actors + 1))`` trials run at once (no more than GPUs where there are;
  ``max_parallel`` lowers it); Tune queues the others, shows the live trial table, restarts a
  trial whose node or process died from its last checkpoint (``max_failures``) and keeps the
  experiment in OUT/tune (``storage``: or any URI Tune takes) so that the same sweep run again
  restores it (`training.sweep_schedule`).
* Run directories: ``OUT/<config>/seed<k>/`` is the trial's run directory
  (`training.rundir`), with ``trial.json`` once it finished (the marker: trial parameters and
  the final counters from the checkpoint); with several learners ``OUT/<learner>/<config>/
  seed<k>/``; with a ``grid`` over training options, each grid point's trials in
  ``OUT/[<learner>/]<option=value,...>/<config>/seed<k>/``, summarised apart. Seeds grouped
  into one learner process (``seeds_per_learner``) are always of one
  learner and config.
* Resumable: a trial with a marker whose parameters match is skipped; a trial with a
  checkpoint but no marker is resumed (or taken as finished when the checkpoint already has
  all its env steps); a trial without either starts afresh (a stale partial
  ``metrics.jsonl`` is removed). A marker or checkpoint written with other parameters is an
  error (use another ``out``).
* Recovery RL trials pre-train on one offline data set, collected once into ``OUT/offline``
  (SAC-Lagrangian and plain SAC trials do not pre-train).
* Table: ``OUT/summary.csv`` and ``OUT/summary.md`` (per learner and config: mean and sample
  standard deviation over seeds of episodes, successes, episodes with each violation type,
  their sum, the success / violation ratio, episodes ended by an (enforced) violation and the
  mean energy drain per episode; and the violations per success, pooled over the seeds),
  ``OUT/trials.csv`` (one row per trial) and ``OUT/summary.png`` (bar charts of the
  interquartile means with their 95 % bootstrap intervals, which summary.csv holds beside the
  means and sds; with several learners grouped by config, one colour per learner, and the
  probability of improvement between them in summary.md). The ratio of a trial
  is ``successes / max(1, force + tank + flow violations)``, a violation counted per episode
  and type (an episode in which the constraint was measured violated at least once). Its
  violations per success are the episodes an enforced violation ended, per success (empty
  without a success); its energy drain is the mean ``energy_used`` (``E_up`` minus the final
  tank energy) of the episode rows of its ``metrics.jsonl`` (`training.sweep_tables`).

The options and their parsers are in `training.sweep_config`, the trials, their states and
markers in `training.sweep_plan`; this module is the entry point and keeps their public names.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.rundir import RunDir
from training.sweep_config import (
    DEFAULT_CONFIGS,
    SweepConfig,
    parse_configs,
    parse_learners,
    parse_seeds,
)
from training.sweep_plan import (
    PER_SUCCESS,
    Trial,
    complete_record,
    energy_per_episode,
    plan,
    trial_record,
)
from training.sweep_schedule import learner_units
from training.sweep_tables import (
    METRICS,
    arm,
    plot,
    plot_learners,
    summarize,
    summary_columns,
    write_table,
)

__all__ = [
    "DEFAULT_CONFIGS",
    "METRICS",
    "PER_SUCCESS",
    "SweepConfig",
    "SweepResult",
    "Trial",
    "complete_record",
    "energy_per_episode",
    "learner_units",
    "parse_configs",
    "parse_learners",
    "parse_seeds",
    "plan",
    "plot",
    "plot_learners",
    "summarize",
    "summary_columns",
    "sweep",
    "trial_record",
    "write_table",
]


@dataclass
class SweepResult:
    """What a sweep did: its directory, every trial, the summary rows and the failed trials."""

    out: Path
    trials: list[Trial]
    rows: list[dict[str, Any]]  # summary.csv rows
    failures: list[tuple[Trial, str]]


def sweep(sc: SweepConfig) -> SweepResult:
    """Run every unfinished trial, then write the table and figure; see the module docstring.
    A failed trial does not stop the others (`SweepResult.failures`)."""
    from training.sweep_schedule import run_trials

    configs, seeds = sc.validate()
    learners = sc.learner_list()
    out = Path(sc.out).resolve()
    shared = any(sc.learner_trial(n).pretrain_source == "auto" for n in learners)
    if shared:
        sc = dataclasses.replace(sc, trial=sc.trial.replace(pretrain_data="none"))
    trials = plan(sc, configs, seeds, out)  # all checks before Ray starts
    fresh = [t for t in trials if t.cfg is not None and t.cfg.resume is None]
    if shared and any(t.learner == "recovery-rl" for t in fresh):
        # Recovery RL pre-trains on offline data: one data set for every trial, collected
        # once into OUT/offline (reused when there), each trial reading its own labels.
        data = _offline_data(out, sc)
        sc = dataclasses.replace(sc, trial=sc.trial.replace(pretrain_data=str(data)))
        trials = plan(sc, configs, seeds, out)
    todo = [t for t in trials if t.record is None]
    size = f"{len(configs)} configs x {len(seeds)} seeds"
    points = sc.grid_points()
    if len(points) > 1:
        size = f"{len(points)} grid points x {size}"
    if sc.per_learner_dirs:
        size = f"{len(learners)} learners x {size}"
    print(
        f"sweep {size} = {len(trials)} trials in {out}: "
        f"{len(trials) - len(todo)} finished (skipped), {len(todo)} to run",
        file=sys.stderr,
    )
    for t in trials:
        if t.record is not None and not RunDir(t.dir).marker.is_file():
            RunDir(t.dir).write_marker(t.record)
    # The experiment holds every trial (finished ones return at once), so that running the
    # same sweep again restores it.
    failures = run_trials(sc, trials, _progress(len(todo))) if todo else []
    done = [t for t in trials if t.record is not None]
    arms = [arm(t) for t in trials]  # learners, with their grid points, in sweep order
    rows = write_table(done, configs, out, list(dict.fromkeys(arms))) if done else []
    return SweepResult(out, trials, rows, failures)


def _offline_data(out: Path, sc: SweepConfig) -> Path:
    """The offline data set every Recovery RL trial pre-trains on, collected into
    ``OUT/offline`` unless it is there."""
    data = out / "offline"
    if not data.exists():
        from offline_data.collect import collect
        from training.session import ray_session

        n = sc.trial.pretrain_transitions
        print(
            f"sweep: collecting {n} offline transitions into {data} (shared by every "
            "trial's pre-training)",
            file=sys.stderr,
        )
        with ray_session():
            workers = max(1, min(2, os.cpu_count() or 1))
            collect(
                n, data, workers=workers, seed=0, progress=True, setpoint=sc.trial.setpoint,
                task=sc.trial.task,
            )  # fmt: skip
    return data


def _progress(total: int) -> Callable[[Trial, str | None, float], None]:
    """The progress line of each finished trial (``sweep [k/total] ...``), numbered in the
    order they finish."""
    finished = 0

    def report(t: Trial, error: str | None, seconds: float) -> None:
        nonlocal finished
        finished += 1
        if error is None:
            assert t.record is not None
            msg = f"{t.record['successes']} successes, {t.record['violations_total']} violations"
        else:
            msg = "FAILED"
        print(
            f"sweep [{finished}/{total}] {t.name} seed {t.seed}: {msg} ({seconds:.0f} s)",
            file=sys.stderr,
        )

    return report

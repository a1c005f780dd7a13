"""``passive-rl sweep``: every (config, seed) trial of ``passive-rl train`` on Ray, one table
(`training.sweep`).

::

    passive-rl sweep --configs agnostic,eb4,eb8,eb10,eb8-ef7 --seeds 0-9 --env-steps 20000 \\
        --out runs/sweep
    passive-rl sweep --learners recovery-rl,sac-lag,sac --configs agnostic,eb8 --seeds 0-2 \\
        --out runs/learners      # every learner on every config: OUT/<learner>/<config>/seed<k>

Takes every training option of ``train`` (generated from `training.TrainConfig`, grouped by
its sections) and passes it to each trial (``--learners`` sets each trial's ``--learner``; the
table then has one row per learner and config). As a Ray job::

    ray start --head --dashboard-host 127.0.0.1
    ray job submit --address http://127.0.0.1:8265 --working-dir . -- \\
        passive-rl sweep --configs agnostic,eb8 --seeds 0-2 --out "$PWD/runs/sweep"

(give ``--out`` as an absolute path: a job's working directory is a temporary copy; on a
multi-node cluster OUT must be on a file system every node sees).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from training.config import SECTIONS, TrainConfig
from training.options import add_option_groups, add_options, from_namespace
from training.sweeps import SweepConfig

SWEEP_FIELDS = [f for f in dataclasses.fields(SweepConfig) if f.name != "trial"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="train every config x seed on Ray; table + bar charts over seeds"
    )
    add_options(p, SweepConfig, SWEEP_FIELDS)
    add_option_groups(
        p,
        TrainConfig,
        TrainConfig.fields_with_role("train", "output"),
        SECTIONS,
        description="passed to every trial's passive-rl train",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.sweeps import sweep

    trial = from_namespace(TrainConfig, args)
    result = sweep(from_namespace(SweepConfig, args, trial=trial))
    if result.rows:
        out = result.out
        print(f"sweep table: {out / 'summary.csv'}, {out / 'summary.md'}, {out / 'summary.png'}")
        print((out / "summary.md").read_text(encoding="utf-8"))
    for t, err in result.failures:
        print(f"sweep: trial {t.name} seed {t.seed} failed: {err}", file=sys.stderr)
    return 1 if result.failures else 0

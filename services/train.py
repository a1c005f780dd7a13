"""``passive-rl train``: one distributed Recovery RL training run (`training.train`).

The options are generated from `training.TrainConfig` (one per field, its docstring as the
help, one argument group per section of the config); this module only parses them and prints
the result. See `training.trainer` for the
order of work, `training.driver` for the loop and `training.rundir` for what the run
directory holds.
"""

from __future__ import annotations

import argparse

from training.config import SECTIONS, TrainConfig
from training.options import add_option_groups, from_namespace


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="distributed Recovery RL training (Ray actors + learner)")
    add_option_groups(
        p, TrainConfig, TrainConfig.fields_with_role("run", "train", "output"), SECTIONS
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.trainer import train

    result = train(from_namespace(TrainConfig, args))
    if result.interrupted:
        import sys

        print(result.summary(), file=sys.stderr)
        return 130
    print(result.summary())
    return 0

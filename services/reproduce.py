"""``passive-rl reproduce``: the paper's experiments end to end, resumable.

::

    passive-rl reproduce --scale small --out runs/reproduce-small   # 2 cores: about three hours
    passive-rl reproduce --scale paper --out runs/reproduce-paper
    passive-rl reproduce --scale small --dry-run                    # print the stages only

The stages (offline data, the sweep, plain SAC beside it at scale ``small``, the model test,
the deployment experiment, the report), what makes each one done and what the run writes
beside them are in `training.reproduce`; each stage is a ``passive-rl`` command, run here in
this process (``services.cli.main``). This module parses the options, prints the plan or runs
it. A stage that fails stops the run with its exit status; running the command again
continues from there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from training.reproduce import REPORT_FILE, TASK_SCALES
from training.reproduce import SCALES as SCALES  # re-exported: they were defined here


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the paper's experiments end to end (resumable)")
    p.add_argument("--scale", choices=sorted(SCALES), default="small", help="sizes (small)")
    p.add_argument(
        "--task",
        choices=["maze", *sorted(TASK_SCALES)],
        default="maze",
        help="the task (default maze: the paper's experiments; peg-in-hole: Recovery RL on "
        "agnostic, eb4 and eb4-ef5 and plain SAC on agnostic and eb4, 3 seeds, scale small "
        "only)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output directory (default: runs/reproduce-SCALE, runs/reproduce-TASK-SCALE for "
        "another task)",
    )
    p.add_argument("--report", default=None, help=f"report file (default: OUT/{REPORT_FILE})")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the stage commands and the estimated wall time of each scale, here and on "
        "a 16-core machine (from a short measurement of --estimate-seconds per rate)",
    )
    p.add_argument(
        "--estimate-seconds",
        type=float,
        default=2.0,
        help="dry run: seconds per measured rate for the estimate (0: no estimate; default 2)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from services import cli
    from services.curves import plot_sweep_curves
    from training.reproduce import check_scale, report_inputs, run_stages, stages

    # Absolute paths: the stage commands are exact wherever they are run from (and
    # `offline collect` needs an absolute --out).
    name = args.scale if args.task == "maze" else f"{args.task}-{args.scale}"
    out = (Path(args.out) if args.out else Path("runs") / f"reproduce-{name}").resolve()
    report = Path(args.report).resolve() if args.report else out / REPORT_FILE
    plan = stages(args.scale, out, report, args.task)
    if args.dry_run:
        for i, st in enumerate(plan, 1):
            state = "done, skipped" if st.done else "to run"
            print(f"{i}. {st.name} ({state}): {st.command}")
        if args.estimate_seconds > 0 and args.task == "maze":  # the estimate is the maze's
            from bench.estimate import print_estimates

            print_estimates(args.estimate_seconds, SCALES)
        return 0
    inputs = report_inputs(check_scale(args.scale, args.task))
    rc = run_stages(plan, out, report, cli.main, plot_sweep_curves, inputs)
    if rc == 0:
        print(f"reproduce: report {report}")
    return rc

"""``passive-rl reproduce``: the paper's experiments end to end, resumable.

::

    passive-rl reproduce --scale small --out runs/reproduce-small   # 2 cores: under two hours
    passive-rl reproduce --scale paper --out runs/reproduce-paper
    passive-rl reproduce --scale small --dry-run                    # print the stages only

Stages, in order, each a ``passive-rl`` command run in this process (``services.cli.main``):

1. ``offline``: ``offline collect`` -> ``OUT/offline`` (skipped when it exists);
2. ``sweep``: ``sweep`` -> ``OUT/sweep`` (skipped when ``summary.csv`` and every trial's
   ``trial.json`` exist; the sweep itself also skips finished trials and resumes the others).
   Where the sweep command takes ``--pretrain-data``, the offline data set is passed to it;
3. ``model-test``: ``evaluate model-test`` -> ``OUT/model-test`` (skipped when
   ``model_test.csv`` exists);
4. ``deploy``: ``evaluate deploy`` -> ``OUT/deploy`` (skipped when ``deploy_summary.csv``
   exists);
5. ``report``: ``evaluate report`` -> ``OUT/README.md`` (or ``--report``, e.g.
   ``docs/results/README.md``), always rebuilt (it only reads CSVs).

``OUT/commands.txt`` lists the stage commands (the report quotes it). A stage that fails stops
the run with its exit status; running the command again continues from there.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

#: Sizes per scale. small: about 1.5 h on 2 CPU cores; paper: the paper's sizes.
SCALES: dict[str, dict[str, object]] = {
    "small": {
        "transitions": 5_000,
        "configs": "agnostic,eb4,eb8,eb8-ef7",
        "seeds": 2,
        "env_steps": 10_000,
        "episodes": 20,
        "test_seeds": 2,
        "pretrain_updates": 1_000,
    },
    "paper": {
        "transitions": 40_000,
        "configs": "agnostic,eb4,eb6,eb8,eb10,eb8-ef3,eb8-ef5,eb8-ef7",
        "seeds": 10,
        "env_steps": 20_000,
        "episodes": 100,
        "test_seeds": 3,
        "pretrain_updates": 10_000,
    },
}
COMMANDS_FILE = "commands.txt"
REPORT_FILE = "README.md"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the paper's experiments end to end (resumable)")
    p.add_argument("--scale", choices=sorted(SCALES), default="small", help="sizes (small)")
    p.add_argument("--out", default=None, help="output directory (default: runs/reproduce-SCALE)")
    p.add_argument("--report", default=None, help=f"report file (default: OUT/{REPORT_FILE})")
    p.add_argument("--dry-run", action="store_true", help="print the stage commands only")
    p.set_defaults(func=run)


@dataclass
class Stage:
    name: str
    argv: list[str]
    done: bool

    @property
    def command(self) -> str:
        return "passive-rl " + " ".join(shlex.quote(a) for a in self.argv)


def _sweep_options() -> set[str]:
    """Option strings the installed ``sweep`` command takes (empty when it is absent)."""
    from services.cli import build_parser

    parser = build_parser()
    for action in parser._subparsers._group_actions:  # the sub-command table
        choices = getattr(action, "choices", None) or {}
        if "sweep" in choices:
            return {s for a in choices["sweep"]._actions for s in a.option_strings}
    return set()


def _sweep_done(sweep: Path, configs: list[str], seeds: int) -> bool:
    if not (sweep / "summary.csv").is_file():
        return False
    return all(
        (sweep / c / f"seed{s}" / "trial.json").is_file() for c in configs for s in range(seeds)
    )


def stages(scale: str, out: Path, report: Path | None = None) -> list[Stage]:
    sz = SCALES[scale]
    configs = str(sz["configs"]).split(",")
    seeds = int(sz["seeds"])  # type: ignore[arg-type]
    offline, sweep = out / "offline", out / "sweep"
    model_test, deploy = out / "model-test", out / "deploy"
    sweep_argv = [
        "sweep",
        "--configs",
        str(sz["configs"]),
        "--seeds",
        f"0-{seeds - 1}",
        "--env-steps",
        str(sz["env_steps"]),
        "--out",
        str(sweep),
    ]
    if "--pretrain-data" in _sweep_options():
        sweep_argv += ["--pretrain-data", str(offline)]
        sweep_argv += ["--pretrain-updates", str(sz["pretrain_updates"])]
    eval_common = ["--runs", str(sweep), "--episodes", str(sz["episodes"])]
    eval_common += ["--seeds", str(sz["test_seeds"])]
    return [
        Stage(
            "offline",
            [
                "offline",
                "collect",
                "--transitions",
                str(sz["transitions"]),
                "--out",
                str(offline),
                "--no-progress",
            ],
            offline.is_dir() and any(offline.iterdir()),
        ),
        Stage("sweep", sweep_argv, _sweep_done(sweep, configs, seeds)),
        Stage(
            "model-test",
            ["evaluate", "model-test", *eval_common, "--out", str(model_test)],
            (model_test / "model_test.csv").is_file(),
        ),
        Stage(
            "deploy",
            ["evaluate", "deploy", *eval_common, "--out", str(deploy)],
            (deploy / "deploy_summary.csv").is_file(),
        ),
        Stage(
            "report",
            [
                "evaluate",
                "report",
                "--sweep",
                str(sweep),
                "--model-test",
                str(model_test),
                "--deploy",
                str(deploy),
                "--commands",
                str(out / COMMANDS_FILE),
                "--out",
                str(report or out / REPORT_FILE),
            ],
            False,
        ),
    ]


def run(args: argparse.Namespace) -> int:
    from services import cli

    # Absolute paths: the stage commands are exact wherever they are run from (and
    # `offline collect` needs an absolute --out).
    out = (Path(args.out) if args.out else Path("runs") / f"reproduce-{args.scale}").resolve()
    report = Path(args.report).resolve() if args.report else out / REPORT_FILE
    plan = stages(args.scale, out, report)
    if args.dry_run:
        for i, st in enumerate(plan, 1):
            state = "done, skipped" if st.done else "to run"
            print(f"{i}. {st.name} ({state}): {st.command}")
        return 0
    if not plan[1].done and not _sweep_options():
        raise ValueError("the sweep command is not part of this build (services/sweep.py)")
    out.mkdir(parents=True, exist_ok=True)
    (out / COMMANDS_FILE).write_text("\n".join(st.command for st in plan) + "\n", encoding="utf-8")
    for i, st in enumerate(plan, 1):
        if st.done:
            print(f"reproduce: stage {i} {st.name}: outputs exist, skipped", file=sys.stderr)
            continue
        print(f"reproduce: stage {i} {st.name}: {st.command}", file=sys.stderr)
        rc = cli.main(st.argv)
        if rc:
            print(
                f"reproduce: stage {st.name} failed (exit {rc}); rerun to resume", file=sys.stderr
            )
            return rc
    print(f"reproduce: report {report}")
    return 0

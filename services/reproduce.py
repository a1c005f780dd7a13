"""``passive-rl reproduce``: the paper's experiments end to end, resumable.

::

    passive-rl reproduce --scale small --out runs/reproduce-small   # 2 cores: about three hours
    passive-rl reproduce --scale paper --out runs/reproduce-paper
    passive-rl reproduce --scale small --dry-run                    # print the stages only

Stages, in order, each a ``passive-rl`` command run in this process (``services.cli.main``):

1. ``offline``: ``offline collect`` -> ``OUT/offline`` (skipped when it exists);
2. ``sweep``: ``sweep`` -> ``OUT/sweep`` (skipped when ``summary.csv`` and every trial's
   ``trial.json`` exist; the sweep itself also skips finished trials and resumes the others).
   Recovery RL, the default learner: every trial pre-trains on the offline data set;
   ``sweep-sac`` (scale ``small``): the same sweep with plain SAC (``--learner sac``) on
   ``agnostic`` and ``eb8`` -> ``OUT/sweep-sac``, the comparison for Recovery RL's violations
   per success;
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
import json
import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from training.config import LearnerName

#: Sizes per scale. small: about 3 h on 2 CPU cores (Recovery RL on four configs, plain SAC
#: on two); paper: the paper's sizes.
SCALES: dict[str, dict[str, object]] = {
    "small": {
        "transitions": 40_000,
        # The four configs of the paper's model test (Table 3): none, two budgets, a budget
        # and a flow limit.
        "configs": "agnostic,eb4,eb8,eb8-ef7",
        "seeds": 3,
        # Recovery RL with the default offline data learned the maze in 4,000 to 15,000
        # steps (docs/results/recovery_rl); the 4 J budget and the flow limit take longer
        # (rounds four and five there).
        "env_steps": 20_000,
        "env_steps_for": {"eb4": 35_000, "eb8-ef7": 35_000},
        "episodes": 100,  # per model in the model test
        "deploy_episodes": 40,  # per model and mode in the deployment experiment
        "test_seeds": 3,
        "pretrain_updates": 3_000,
        "train_args": [],  # Recovery RL with its defaults, pre-trained on the offline data
        # Plain SAC beside it, without and with a budget: what Recovery RL is for.
        "comparison_configs": "agnostic,eb8",
        "comparison_args": ["--learner", "sac"],
    },
    "paper": {
        "transitions": 40_000,
        "configs": "agnostic,eb4,eb6,eb8,eb10,eb8-ef3,eb8-ef5,eb8-ef7",
        "seeds": 10,
        "env_steps": 20_000,
        "episodes": 100,
        "deploy_episodes": 100,
        "test_seeds": 3,
        "pretrain_updates": 10_000,
        "train_args": [],  # the paper's Recovery RL, pre-trained on the offline data
        "comparison_configs": "",  # no plain SAC sweep at the paper's scale
        "comparison_args": [],
    },
}
COMMANDS_FILE = "commands.txt"
REPORT_FILE = "README.md"
#: Training success over env steps per config, drawn from the sweep's metrics.
CURVES_FILE = "training_curves.png"
#: What `publish` copies next to a report outside OUT.
LIGHT = {".csv", ".md", ".png", ".json"}
MARKER_FILE = "trial.json"
#: Wall time of every stage run, which the report sums up.
TIMES_FILE = "stage_times.json"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the paper's experiments end to end (resumable)")
    p.add_argument("--scale", choices=sorted(SCALES), default="small", help="sizes (small)")
    p.add_argument("--out", default=None, help="output directory (default: runs/reproduce-SCALE)")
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


@dataclass
class Stage:
    name: str
    argv: list[str]
    done: bool

    @property
    def command(self) -> str:
        return "passive-rl " + " ".join(shlex.quote(a) for a in self.argv)

    def shown(self, cwd: Path) -> str:
        """The command with paths under `cwd` relative to it (what commands.txt records)."""
        root = str(cwd.resolve()) + os.sep
        rel = [a[len(root) :] if a.startswith(root) else a for a in self.argv]
        return "passive-rl " + " ".join(shlex.quote(a) for a in rel)


def _args(value: object) -> list[str]:
    """A scale's list of extra training options."""
    return [str(a) for a in value] if isinstance(value, list) else []


def _learner(train_args: list[str]) -> LearnerName:
    """The learner a scale's training options pick, read as ``passive-rl sweep`` reads them
    (its own options left aside)."""
    from training.config import TrainConfig
    from training.options import add_options, from_namespace

    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    add_options(parser, TrainConfig, TrainConfig.fields_with_role("train", "output"))
    known, _ = parser.parse_known_args(train_args)
    return from_namespace(TrainConfig, known).learner


def _sweep_done(sweep: Path, configs: list[str], seeds: int) -> bool:
    if not (sweep / "summary.csv").is_file():
        return False
    return all(
        (sweep / c / f"seed{s}" / "trial.json").is_file() for c in configs for s in range(seeds)
    )


def stages(scale: str, out: Path, report: Path | None = None) -> list[Stage]:
    """The stages (five; six with a plain SAC comparison); with `report` outside OUT, the
    report reads the copies `publish` puts next to it."""
    sz = SCALES[scale]
    src = out if report is None or report.parent == out else report.parent
    configs = str(sz["configs"]).split(",")
    seeds = int(sz["seeds"])  # type: ignore[arg-type]
    offline, sweep = out / "offline", out / "sweep"
    model_test, deploy = out / "model-test", out / "deploy"

    def sweep_argv(configs_arg: str, dest: Path, train_args: list[str]) -> list[str]:
        argv = ["sweep", "--configs", configs_arg, "--seeds", f"0-{seeds - 1}"]
        argv += ["--env-steps", str(sz["env_steps"])]
        steps_for = {
            c: n
            for c, n in dict(sz.get("env_steps_for", {})).items()  # type: ignore[call-overload]
            if c in configs_arg.split(",")
        }
        if steps_for:
            argv += ["--env-steps-for", ",".join(f"{c}={n}" for c, n in steps_for.items())]
        argv += ["--out", str(dest), *train_args]
        if _learner(train_args) == "recovery-rl":  # pre-training only matters to it
            argv += ["--pretrain-data", str(offline)]
            argv += ["--pretrain-updates", str(sz["pretrain_updates"])]
        return argv

    main_sweep = Stage(
        "sweep",
        sweep_argv(str(sz["configs"]), sweep, _args(sz["train_args"])),
        _sweep_done(sweep, configs, seeds),
    )
    comparison: list[Stage] = []
    if sz["comparison_configs"]:
        sac = out / "sweep-sac"
        sac_configs = str(sz["comparison_configs"])
        comparison.append(
            Stage(
                "sweep-sac",
                sweep_argv(sac_configs, sac, _args(sz["comparison_args"])),
                _sweep_done(sac, sac_configs.split(","), seeds),
            )
        )
    eval_common = ["--runs", str(sweep), "--seeds", str(sz["test_seeds"])]
    test_episodes = ["--episodes", str(sz["episodes"])]
    deploy_episodes = ["--episodes", str(sz.get("deploy_episodes", sz["episodes"]))]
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
        main_sweep,
        *comparison,
        Stage(
            "model-test",
            ["evaluate", "model-test", *eval_common, *test_episodes, "--out", str(model_test)],
            (model_test / "model_test.csv").is_file(),
        ),
        Stage(
            "deploy",
            ["evaluate", "deploy", *eval_common, *deploy_episodes, "--out", str(deploy)],
            (deploy / "deploy_summary.csv").is_file(),
        ),
        Stage(
            "report",
            [
                "evaluate",
                "report",
                "--sweep",
                str(src / "sweep"),
                "--model-test",
                str(src / "model-test"),
                "--deploy",
                str(src / "deploy"),
                *(["--comparison", str(src / "sweep-sac")] if comparison else []),
                "--commands",
                str(src / COMMANDS_FILE),
                "--out",
                str(report or out / REPORT_FILE),
            ],
            False,
        ),
    ]


def publish(out: Path, dest: Path) -> None:
    """Draw the sweep's training curves, then, where DEST is not OUT, copy what the report reads
    (tables, figures, run info, trial markers, commands, stage times; no checkpoints, replay
    buffers or data sets) from OUT to DEST, in the same layout."""
    from services.curves import plot_sweep_curves

    sweep = out / "sweep"
    if any(sweep.glob("*/seed*/metrics.jsonl")):
        plot_sweep_curves(sweep, sweep / CURVES_FILE)
    if dest.resolve() == out.resolve():
        return
    files = [out / COMMANDS_FILE, out / TIMES_FILE, *sweep.glob(f"*/seed*/{MARKER_FILE}")]
    for sub in ("sweep", "sweep-sac", "model-test", "deploy"):
        shutil.rmtree(dest / sub, ignore_errors=True)  # no stale files from an older run
        if (out / sub).is_dir():
            files += [f for f in (out / sub).iterdir() if f.is_file() and f.suffix in LIGHT]
    for f in files:
        if f.is_file():
            target = dest / f.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)


def _record_time(out: Path, stage: str, start: float, end: float, rc: int) -> None:
    """Append one stage run to OUT/stage_times.json (a resumed stage gets several entries)."""
    path = out / TIMES_FILE
    times = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else []
    times.append({"stage": stage, "start": start, "end": end, "seconds": end - start, "rc": rc})
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(times, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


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
        if args.estimate_seconds > 0:
            from bench.estimate import print_estimates

            print_estimates(args.estimate_seconds, SCALES)
        return 0
    out.mkdir(parents=True, exist_ok=True)
    commands = "\n".join(st.shown(Path.cwd()) for st in plan) + "\n"
    (out / COMMANDS_FILE).write_text(commands, encoding="utf-8")
    for i, st in enumerate(plan, 1):
        if st.done:
            print(f"reproduce: stage {i} {st.name}: outputs exist, skipped", file=sys.stderr)
            continue
        if st.name == "report":
            publish(out, report.parent)
        print(f"reproduce: stage {i} {st.name}: {st.command}", file=sys.stderr)
        t0 = time.time()
        rc = cli.main(st.argv)
        if st.name != "report":
            _record_time(out, st.name, t0, time.time(), rc)
        if rc:
            print(
                f"reproduce: stage {st.name} failed (exit {rc}); rerun to resume", file=sys.stderr
            )
            return rc
    print(f"reproduce: report {report}")
    return 0

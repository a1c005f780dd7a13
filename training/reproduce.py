"""The paper's experiments end to end (``passive-rl reproduce``), as a plan of command lines.

Stages, in order, each a ``passive-rl`` command line (`Stage`) that the caller runs (the
command module runs each in its own process, through ``services.cli.main``):

1. ``offline``: ``offline collect`` -> ``OUT/offline`` (done when it exists);
2. ``sweep``: ``sweep`` -> ``OUT/sweep`` (done when ``summary.csv`` and every trial's
   ``trial.json`` exist; the sweep itself also skips finished trials and resumes the others).
   Recovery RL, the default learner: every trial pre-trains on the offline data set;
   ``sweep-sac`` (scale ``small``): the same sweep with plain SAC (``--learner sac``) on
   ``agnostic`` and ``eb8`` -> ``OUT/sweep-sac``, the comparison for Recovery RL's violations
   per success;
3. ``model-test``: ``evaluate model-test`` -> ``OUT/model-test`` (done when
   ``model_test.csv`` exists);
4. ``deploy``: ``evaluate deploy`` -> ``OUT/deploy`` (done when ``deploy_summary.csv``
   exists);
5. ``efficiency``: ``evaluate efficiency`` of agnostic and eb8 behind the layer over tank
   budgets and flow limits -> ``OUT/efficiency`` (done when ``efficiency_claims.csv``
   exists), which claim 3 reads;
6. scale ``breadth`` only, on the comparison configs (agnostic, eb8): plain SAC with the
   offline data and SAC-Lagrangian without and with it (``sweep-sac-data``,
   ``sweep-sac-lag``, ``sweep-sac-lag-data``); the paper's own settings (``--grid
   variant=paper-faithful`` -> ``OUT/paper-faithful/{sweep,model-test,deploy}``); and the 2 x 2
   of constraint and reward shaping (agnostic with eb8's energy cost, eb8 without it ->
   ``sweep-shaping-agnostic``, ``sweep-shaping-eb8``, their ``efficiency-shaping``);
7. ``report``: ``evaluate report`` -> ``OUT/README.md`` (or another report file), never done
   (it only reads CSVs, and is always rebuilt); at scale ``breadth`` with every comparison,
   the paper-faithful rows and the 2 x 2.

`run_stages` runs the plan: it writes ``OUT/commands.txt`` (the stage commands, which the
report quotes), skips the stages that are done, records each stage's wall time in
``OUT/stage_times.json`` and stops at the first stage that fails, with its exit status;
running again continues from there. Before the report it draws the sweep's training curves
and, for a report outside OUT, copies what the report reads next to it (`publish`).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: SAC-Lagrangian at the point its search on eb8 picked (docs/results/breadth/sac-lag-search).
SAC_LAGRANGIAN_ARGS = ["--learner", "sac-lag", "--lagrange-kp", "2.0", "--lagrange-ki", "0.2",
                       "--cost-limit", "0.02"]  # fmt: skip
#: The grid point of the paper's own settings (`training.sweep_config`); its sweep, model test
#: and deployment go to OUT/paper-faithful/{sweep,model-test,deploy}.
PAPER_FAITHFUL = "paper-faithful"
#: The efficiency experiment of the 2 x 2 of constraint and reward shaping.
SHAPING_EFFICIENCY = "efficiency-shaping"

#: Sizes per scale. small: about 3 h on 2 CPU cores (Recovery RL on four configs, plain SAC
#: on two); breadth: every config of the paper at 5 seeds; paper: the paper's sizes.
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
    # The paper's configs at 5 seeds with this project's step counts (docs/results/breadth):
    # about 3.6 h of training on 2 cores, one config's 5 seeds at a time.
    "breadth": {
        "transitions": 40_000,
        "configs": "agnostic,eb4,eb6,eb8,eb10,eb8-ef3,eb8-ef5,eb8-ef7",
        "seeds": 5,
        "env_steps": 20_000,
        "env_steps_for": {c: 35_000 for c in ("eb4", "eb6", "eb8-ef3", "eb8-ef5", "eb8-ef7")},
        "episodes": 100,
        "deploy_episodes": 100,
        "test_seeds": 5,
        "pretrain_updates": 3_000,
        "train_args": [],
        "comparison_configs": "agnostic,eb8",
        "comparison_args": ["--learner", "sac"],
        # On the comparison configs, beside plain SAC without data: plain SAC with the offline
        # data, SAC-Lagrangian at its searched point without and with it (each a comparison
        # row of the report), the paper's own settings (`paper_faithful`) and the 2 x 2 of
        # constraint and reward shaping (`shaping`); docs/results/breadth.
        "more_comparisons": [
            ("sweep-sac-data", ["--learner", "sac"], True),
            ("sweep-sac-lag", SAC_LAGRANGIAN_ARGS, False),
            ("sweep-sac-lag-data", SAC_LAGRANGIAN_ARGS, True),
        ],
        "paper_faithful": True,
        "shaping": True,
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
#: The other tasks' experiment (``reproduce --task``): Recovery RL on agnostic, a budget and a
#: budget with a flow limit, plain SAC on the first two, the model test and the deployment of
#: both, and the task's report
#: (`training.task_report`); no efficiency stage (claim 3 is the maze's).
TASK_SCALES: dict[str, dict[str, dict[str, object]]] = {
    "peg-in-hole": {
        # docs/results/peg_in_hole: Recovery RL learned every config in 3 of 3 seeds at
        # 20,000 steps, 13 to 23 min for the three seeds on 2 cores; the budget does not bind
        # on this task, the flow limit (eb4-ef5) does.
        "small": {
            "transitions": 40_000,
            "configs": "agnostic,eb4,eb4-ef5",
            "seeds": 3,
            "env_steps": 20_000,
            "episodes": 100,
            "deploy_episodes": 100,
            "test_seeds": 3,
            "pretrain_updates": 3_000,
            "train_args": [],
            "comparison_configs": "agnostic,eb4",
            "comparison_args": ["--learner", "sac"],
        },
    },
}
COMMANDS_FILE = "commands.txt"
#: The configs the efficiency experiment compares: the agnostic baseline and one aware config.
EFFICIENCY_CONFIGS = ("agnostic", "eb8")
#: The tank budgets and flow limits the efficiency experiments deploy behind.
EFFICIENCY_SETTINGS = ("--budgets", "6,10", "--flows=-0.5,-1,-2,none")
REPORT_FILE = "README.md"
#: Training success over env steps per config, drawn from the sweep's metrics.
CURVES_FILE = "training_curves.png"
#: The directories every report reads (`report_inputs` adds a scale's further rows).
REPORT_INPUTS = ("sweep", "sweep-sac", "model-test", "deploy", "deploy-sac", "efficiency")
#: What `publish` copies next to a report outside OUT.
LIGHT = {".csv", ".md", ".png", ".json"}
MARKER_FILE = "trial.json"
#: Wall time of every stage run, which the report sums up.
TIMES_FILE = "stage_times.json"


@dataclass
class Stage:
    """One stage: its name, its ``passive-rl`` arguments, and whether its outputs exist."""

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


def check_scale(scale: str, task: str = "maze") -> dict[str, object]:
    """The sizes of `scale` for `task`; ValueError naming the scales (or tasks) for another
    name."""
    if task != "maze":
        if task not in TASK_SCALES:
            raise ValueError(f"--task={task!r} is not one of {['maze', *sorted(TASK_SCALES)]}")
        if scale not in TASK_SCALES[task]:
            raise ValueError(
                f"scale {scale!r}: the {task} task has the scales {sorted(TASK_SCALES[task])}"
            )
        return TASK_SCALES[task][scale]
    if scale not in SCALES:
        raise ValueError(f"scale {scale!r} is not one of {sorted(SCALES)}")
    return SCALES[scale]


def _task_args(task: str) -> list[str]:
    return [] if task == "maze" else ["--task", task]


def _args(value: object) -> list[str]:
    """A scale's list of extra training options."""
    return [str(a) for a in value] if isinstance(value, list) else []


def _pretrains(train_args: list[str]) -> bool:
    """Whether the learner a scale's training options pick pre-trains on offline data
    (`TrainConfig.pretrains`), the options read as ``passive-rl sweep`` reads them (its own
    options left aside)."""
    from training.config import TrainConfig
    from training.options import add_options, from_namespace

    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    add_options(parser, TrainConfig, TrainConfig.fields_with_role("train", "output"))
    known, _ = parser.parse_known_args(train_args)
    return from_namespace(TrainConfig, known).pretrains


def _sweep_done(sweep: Path, configs: list[str], seeds: int, point: str = "") -> bool:
    """Whether `sweep` has its summary and every trial's marker (under the grid `point`'s
    directory for a grid sweep)."""
    if not (sweep / "summary.csv").is_file():
        return False
    runs = sweep / point if point else sweep
    return all(
        (runs / c / f"seed{s}" / MARKER_FILE).is_file() for c in configs for s in range(seeds)
    )


def _sweep_stage(
    name: str,
    sz: dict[str, Any],
    configs: str,
    dest: Path,
    extra: object,
    offline: Path,
    task: str = "maze",
    data: bool = False,
    point: str = "",
) -> Stage:
    """A sweep of `configs` over the scale's seeds into `dest`, with the training options
    `extra`; Recovery RL pre-trains on the `offline` data (the other learners have nothing to
    pre-train, and get the data in their replays only with `data`). `point`: the grid point
    the options name (``--grid variant=POINT``), under whose directory the runs land."""
    seeds = int(sz["seeds"])
    argv = ["sweep", *_task_args(task), "--configs", configs, "--seeds", f"0-{seeds - 1}"]
    argv += ["--env-steps", str(sz["env_steps"])]
    steps_for = {
        c: n for c, n in dict(sz.get("env_steps_for", {})).items() if c in configs.split(",")
    }
    if steps_for:
        argv += ["--env-steps-for", ",".join(f"{c}={n}" for c, n in steps_for.items())]
    train_args = _args(extra)
    argv += ["--out", str(dest), *train_args]
    if _pretrains(train_args):
        argv += ["--pretrain-data", str(offline)]
        argv += ["--pretrain-updates", str(sz["pretrain_updates"])]
    elif data:
        argv += ["--pretrain-data", str(offline)]
    return Stage(name, argv, _sweep_done(dest, configs.split(","), seeds, point))


def _offline_stage(sz: dict[str, Any], offline: Path, task: str = "maze") -> Stage:
    argv = ["offline", "collect", *_task_args(task), "--transitions", str(sz["transitions"])]
    argv += ["--out", str(offline), "--no-progress"]
    return Stage("offline", argv, offline.is_dir() and any(offline.iterdir()))


def _evaluation_stages(
    sz: dict[str, Any], out: Path, task: str = "maze", comparison: bool = False
) -> list[Stage]:
    """The model test, the deployment experiment and, where the sweep has agnostic and an
    aware config, the efficiency experiment (claim 3) on the main sweep's runs. Another task:
    the model test of every learner's runs (both sweeps), the deployment of each sweep (one
    learner each: ``deploy``, ``deploy-sac``), no efficiency."""
    model_test, deploy, efficiency = out / "model-test", out / "deploy", out / "efficiency"
    seeds = ["--seeds", str(sz["test_seeds"])]
    common = ["--runs", str(out / "sweep"), *seeds]
    test_episodes = ["--episodes", str(sz["episodes"])]
    deploy_episodes = ["--episodes", str(sz.get("deploy_episodes", sz["episodes"]))]
    tested = common if task == "maze" else ["--runs", str(out), *seeds]
    evaluations = [
        Stage(
            "model-test",
            ["evaluate", "model-test", *tested, *test_episodes, "--out", str(model_test)],
            (model_test / "model_test.csv").is_file(),
        ),
        Stage(
            "deploy",
            ["evaluate", "deploy", *common, *deploy_episodes, "--out", str(deploy)],
            (deploy / "deploy_summary.csv").is_file(),
        ),
    ]
    if task != "maze":
        if comparison:
            other = out / "deploy-sac"
            argv = ["evaluate", "deploy", "--runs", str(out / "sweep-sac"), *seeds]
            argv += [*deploy_episodes, "--out", str(other)]
            evaluations.append(Stage("deploy-sac", argv, (other / "deploy_summary.csv").is_file()))
        return evaluations
    return [
        *evaluations,
        Stage(
            "efficiency",
            [
                "evaluate",
                "efficiency",
                *common,
                *deploy_episodes,
                "--configs",
                ",".join(EFFICIENCY_CONFIGS),
                *EFFICIENCY_SETTINGS,
                "--out",
                str(efficiency),
            ],
            (efficiency / "efficiency_claims.csv").is_file(),
        ),
    ]


def _shaping_sweeps() -> list[tuple[str, str, float]]:
    """The 2 x 2's two trainings beside the efficiency configs' own (`training.shaping`):
    agnostic with the aware config's energy cost, the aware config without it, as (stage
    and directory name, config, energy cost per J)."""
    from training.config import TrainConfig

    baseline, aware = EFFICIENCY_CONFIGS
    cost = TrainConfig(config=aware).effective_energy_cost
    return [(f"sweep-shaping-{baseline}", baseline, cost), (f"sweep-shaping-{aware}", aware, 0.0)]


def _more_stages(sz: dict[str, Any], out: Path, offline: Path) -> list[Stage]:
    """The scale's rows beside the main sweep and plain SAC (scale ``breadth``): the further
    comparison sweeps (`more_comparisons`), the paper's own settings with their model test and
    deployment (`paper_faithful`), and the 2 x 2 of constraint and reward shaping (`shaping`):
    its two sweeps and their efficiency experiment."""
    configs = str(sz["comparison_configs"])
    plan = [
        _sweep_stage(name, sz, configs, out / name, args, offline, data=data)
        for name, args, data in sz.get("more_comparisons", [])
    ]
    seeds = ["--seeds", str(sz["test_seeds"])]
    deploy_episodes = ["--episodes", str(sz.get("deploy_episodes", sz["episodes"]))]
    if sz.get("paper_faithful"):
        pf = out / PAPER_FAITHFUL
        grid = ["--grid", f"variant={PAPER_FAITHFUL}"]
        plan.append(
            _sweep_stage(
                "sweep-paper-faithful", sz, configs, pf / "sweep", grid, offline,
                point=PAPER_FAITHFUL,
            )
        )  # fmt: skip
        runs = ["--runs", str(pf / "sweep" / PAPER_FAITHFUL), *seeds]
        mt, dep = pf / "model-test", pf / "deploy"
        plan += [
            Stage(
                "model-test-paper-faithful",
                ["evaluate", "model-test", *runs, "--episodes", str(sz["episodes"]), "--out",
                 str(mt)],
                (mt / "model_test.csv").is_file(),
            ),
            Stage(
                "deploy-paper-faithful",
                ["evaluate", "deploy", *runs, *deploy_episodes, "--out", str(dep)],
                (dep / "deploy_summary.csv").is_file(),
            ),
        ]  # fmt: skip
    if sz.get("shaping"):
        shaping = _shaping_sweeps()
        for name, config, cost in shaping:
            plan.append(
                _sweep_stage(name, sz, config, out / name, ["--energy-cost", f"{cost:g}"], offline)
            )
        eff = out / SHAPING_EFFICIENCY
        argv = ["evaluate", "efficiency", "--runs", ",".join(str(out / n) for n, _, _ in shaping)]
        argv += [*seeds, *deploy_episodes, *EFFICIENCY_SETTINGS]
        plan.append(
            Stage(SHAPING_EFFICIENCY, [*argv, "--out", str(eff)],
                  (eff / "efficiency_claims.csv").is_file())
        )  # fmt: skip
    return plan


def report_inputs(sz: dict[str, Any]) -> list[str]:
    """The directories of OUT, relative to it, whose tables and figures the report of a scale
    reads (what `publish` copies next to a report outside OUT)."""
    dirs = list(REPORT_INPUTS)
    dirs += [name for name, _, _ in sz.get("more_comparisons", [])]
    if sz.get("paper_faithful"):
        dirs += [f"{PAPER_FAITHFUL}/{d}" for d in ("sweep", "model-test", "deploy")]
    if sz.get("shaping"):
        dirs += [name for name, _, _ in _shaping_sweeps()] + [SHAPING_EFFICIENCY]
    return dirs


def _report_stage(
    src: Path, report: Path, comparison: bool, task: str = "maze", sz: dict[str, Any] | None = None
) -> Stage:
    """The report from the CSVs in `src` (OUT, or the copies next to a report outside it);
    `sz`: the scale, whose further rows (`_more_stages`) the report then reads too."""
    if task != "maze":  # the task's report: both sweeps as one table, no paper
        sweeps = ",".join(str(src / d) for d in ("sweep", "sweep-sac")[: 1 + comparison])
        argv = ["evaluate", "report", "--task", task, "--sweep", sweeps]
        deploys = ",".join(str(src / d) for d in ("deploy", "deploy-sac")[: 1 + comparison])
        argv += ["--model-test", str(src / "model-test"), "--deploy", deploys]
        argv += ["--commands", str(src / COMMANDS_FILE), "--out", str(report)]
        return Stage("report", argv, False)
    argv = ["evaluate", "report", "--sweep", str(src / "sweep")]
    argv += ["--model-test", str(src / "model-test"), "--deploy", str(src / "deploy")]
    sz = sz or {}
    if comparison:
        more = [name for name, _, _ in sz.get("more_comparisons", [])]
        argv += ["--comparison", ",".join(str(src / d) for d in ["sweep-sac", *more])]
    if sz.get("paper_faithful"):
        argv += ["--paper-faithful", str(src / PAPER_FAITHFUL)]
    argv += ["--efficiency", str(src / "efficiency")]
    if sz.get("shaping"):
        argv += ["--shaping", f"{src / 'efficiency'},{src / SHAPING_EFFICIENCY}"]
    argv += ["--commands", str(src / COMMANDS_FILE), "--out", str(report)]
    return Stage("report", argv, False)


def stages(scale: str, out: Path, report: Path | None = None, task: str = "maze") -> list[Stage]:
    """The stages (six; seven with a plain SAC comparison; another task: offline data, the two
    sweeps, model test, deployment, report); with `report` outside OUT, the report reads the
    copies `publish` puts next to it."""
    sz: dict[str, Any] = check_scale(scale, task)
    src = out if report is None or report.parent == out else report.parent
    offline = out / "offline"
    main = _sweep_stage(
        "sweep", sz, str(sz["configs"]), out / "sweep", sz["train_args"], offline, task
    )
    comparison = []
    if sz["comparison_configs"]:
        configs, extra = str(sz["comparison_configs"]), sz["comparison_args"]
        comparison.append(
            _sweep_stage("sweep-sac", sz, configs, out / "sweep-sac", extra, offline, task)
        )
    return [
        _offline_stage(sz, offline, task),
        main,
        *comparison,
        *_evaluation_stages(sz, out, task, bool(comparison)),
        *(_more_stages(sz, out, offline) if comparison and task == "maze" else []),
        _report_stage(src, report or out / REPORT_FILE, bool(comparison), task, sz),
    ]


def publish(
    out: Path,
    dest: Path,
    draw_curves: Callable[[Path, Path], Any],
    inputs: Sequence[str] = REPORT_INPUTS,
) -> None:
    """Draw the sweep's training curves (`draw_curves(sweep, png)`), then, where DEST is not
    OUT, copy what the report reads (the tables, figures and run info of the `inputs`
    directories, `report_inputs`; the trial markers, commands, stage times; no checkpoints,
    replay buffers or data sets) from OUT to DEST, in the same layout."""
    sweep = out / "sweep"
    if any(sweep.glob("*/seed*/metrics.jsonl")):
        draw_curves(sweep, sweep / CURVES_FILE)
    if dest.resolve() == out.resolve():
        return
    files = [out / COMMANDS_FILE, out / TIMES_FILE, *sweep.glob(f"*/seed*/{MARKER_FILE}")]
    for sub in inputs:
        shutil.rmtree(dest / sub, ignore_errors=True)  # no stale files from an older run
        if (out / sub).is_dir():
            files += [f for f in (out / sub).iterdir() if f.is_file() and f.suffix in LIGHT]
    for f in files:
        if f.is_file():
            target = dest / f.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)


def record_time(out: Path, stage: str, start: float, end: float, rc: int) -> None:
    """Append one stage run to OUT/stage_times.json (a resumed stage gets several entries)."""
    path = out / TIMES_FILE
    times = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else []
    times.append({"stage": stage, "start": start, "end": end, "seconds": end - start, "rc": rc})
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(times, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def run_stages(
    plan: list[Stage],
    out: Path,
    report: Path,
    run_command: Callable[[list[str]], int],
    draw_curves: Callable[[Path, Path], Any],
    inputs: Sequence[str] = REPORT_INPUTS,
) -> int:
    """Run the stages that are not done, in order, each with `run_command(argv)` (its exit
    status); see the module docstring. `inputs`: what the report reads (`report_inputs`).
    Progress goes to stderr. Returns 0, or the exit status of the stage that failed."""
    out.mkdir(parents=True, exist_ok=True)
    commands = "\n".join(st.shown(Path.cwd()) for st in plan) + "\n"
    (out / COMMANDS_FILE).write_text(commands, encoding="utf-8")
    for i, st in enumerate(plan, 1):
        if st.done:
            print(f"reproduce: stage {i} {st.name}: outputs exist, skipped", file=sys.stderr)
            continue
        if st.name == "report":
            publish(out, report.parent, draw_curves, inputs)
        print(f"reproduce: stage {i} {st.name}: {st.command}", file=sys.stderr)
        t0 = time.time()
        rc = run_command(st.argv)
        if st.name != "report":
            record_time(out, st.name, t0, time.time(), rc)
        if rc:
            print(
                f"reproduce: stage {st.name} failed (exit {rc}); rerun to resume", file=sys.stderr
            )
            return rc
    return 0

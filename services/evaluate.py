"""``passive-rl evaluate``: the paper's model tests and deployment experiments on saved runs.

::

    passive-rl evaluate model-test --runs runs/sweep --episodes 100 --seeds 3 --out runs/model-test
    passive-rl evaluate deploy --runs runs/sweep --episodes 100 --budget 6 --flow -0.5 \\
        --out runs/deploy
    passive-rl evaluate report --sweep runs/sweep --model-test runs/model-test \\
        --deploy runs/deploy --out docs/results/README.md

* Runs: every directory under ``--runs`` with a ``checkpoint/meta.json`` (the ``train`` /
  ``sweep`` layout). Its config and seed are the checkpoint's ``extra.run.env_config`` /
  ``extra.run.seed`` (what ``train`` stores), else parsed from the path (``<config>/seed<k>``
  as ``sweep`` writes, or ``<config>-s<k>`` as ``train`` does by default); its learner is
  ``extra.run.learner`` (else read from the agent config).
* Episodes: deterministic Recovery RL action selection (`actors.evaluation.EvaluationActor`),
  env reset seeds ``EPISODE_SEED_BASE + i`` for episode i, the same for every model and mode
  (`training.evaluation`, which does the work; `training.report` builds the report).
  Episodes run in parallel on Ray actors (an initialised Ray is used as is; else
  ``RAY_ADDRESS`` joins a cluster; else a local Ray on all cores starts and stops);
  ``--local`` runs them in this process instead.
* ``model-test``: up to ``--seeds`` runs per config and learner (lowest seeds first), each
  under its own training constraint settings (its config, tank monitor mode).
  ``OUT/model_test.csv`` / ``.md`` (per config and learner, as the paper's Table 3: episodes
  with a force / tank / flow violation, summed over seeds, ``-`` where the config does not
  enforce that constraint; successes mean ± sample sd over seeds; a ``learner`` column, shown
  in the Markdown where the runs are of several learners, a sweep of ``--learners``),
  ``OUT/model_test_runs.csv`` (per run), ``OUT/episodes.csv``.
* ``deploy``: runs of one learner (of a sweep of ``--learners``: give ``--runs
  OUT/<learner>``), every selected run without the passivity layer (tank ``monitor``) and
  with it (tank ``filter``), both under the deployment constraints ``{e_up: --budget, edot_low:
  --flow, enforce: force, tank, flow}``. Files: ``deploy_summary.csv`` / ``.md`` and
  ``deploy_runs.csv`` (successes, violations, energy, drain rate per config / run and mode),
  ``deploy_outcomes.png`` (grouped bars), ``energy_progress.csv`` / ``.png`` (tank energy over
  time: mean and ± sd band over all episodes of a config that are still running at that time),
  ``durations.csv`` / ``.png`` (histogram of episode durations), ``episodes.csv``.
* ``efficiency``: every run behind the layer over a grid of budgets and flow limits, energy
  per metre of progress and the rest (`services.evaluate_efficiency`, `training.efficiency`).
* Every command also writes ``OUT/run_info.json`` (its command line and library versions),
  which the report quotes.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from maze.tasks import TASKS
from services import evaluate_efficiency

if TYPE_CHECKING:
    from training.evaluation import Run

# training.evaluation and training.report are imported inside the commands: they load MuJoCo,
# which every other ``passive-rl`` command would then pay for at start-up.


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="model tests, deployment experiments and the report")
    cmds = p.add_subparsers(dest="evaluate_command", required=True, metavar="SUBCOMMAND")

    def common(c: argparse.ArgumentParser, out_default: str) -> None:
        c.add_argument("--runs", required=True, help="directory holding run dirs (e.g. a sweep)")
        c.add_argument("--episodes", type=int, default=100, help="episodes per model (default 100)")
        c.add_argument(
            "--seeds",
            type=int,
            default=3,
            help="at most this many runs per config and learner (default 3)",
        )
        c.add_argument(
            "--out", default=None, help=f"output directory (default: RUNS/{out_default})"
        )
        c.add_argument(
            "--max-steps", type=int, default=200, help="episode time limit in env steps (200)"
        )
        c.add_argument(
            "--configs", default=None, help="comma-separated configs to evaluate (default: all)"
        )
        c.add_argument(
            "--workers", type=int, default=0, help="Ray actors (default 0: one per CPU Ray offers)"
        )
        c.add_argument("--local", action="store_true", help="run in this process, without Ray")

    mt = cmds.add_parser("model-test", help="each model under its own training constraints")
    common(mt, "model-test")
    mt.set_defaults(func=run_model_test)

    dp = cmds.add_parser("deploy", help="each model without and with the passivity layer")
    common(dp, "deploy")
    dp.add_argument("--budget", type=float, default=6.0, help="tank E_up [J] (default 6)")
    dp.add_argument("--flow", type=float, default=-0.5, help="Edot_low [W] (default -0.5)")
    dp.add_argument("--bins", type=int, default=20, help="duration histogram bins (default 20)")
    dp.set_defaults(func=run_deploy)

    evaluate_efficiency.add_parser(cmds)
    evaluate_efficiency.add_traces_parser(cmds)
    evaluate_efficiency.add_training_energy_parser(cmds)

    rp = cmds.add_parser("report", help="Markdown report from the evaluation CSVs")
    rp.add_argument("--out", required=True, help="report file (e.g. docs/results/README.md)")
    rp.add_argument(
        "--sweep",
        default=None,
        help="sweep directory (summary.csv); several, comma-separated, are read as one table",
    )
    rp.add_argument(
        "--model-test", default=None, help="model-test output directory (or several, a,b,...)"
    )
    rp.add_argument("--deploy", default=None, help="deploy output directory (or several, a,b,...)")
    rp.add_argument(
        "--comparison",
        default=None,
        help="comparison sweep directories (e.g. plain SAC, SAC-Lagrangian: a,b,...) set beside "
        "--sweep (optional)",
    )
    rp.add_argument("--commands", default=None, help="file listing the commands run (optional)")
    rp.add_argument(
        "--efficiency",
        default=None,
        help="efficiency experiment directory (evaluate efficiency), for claim 3 (optional)",
    )
    rp.add_argument(
        "--paper-faithful",
        default=None,
        help="directory with sweep/, model-test/ and deploy/ of the paper's own settings "
        "(sweep --grid variant=paper-faithful), set beside the defaults (optional)",
    )
    rp.add_argument(
        "--shaping",
        default=None,
        help="efficiency experiment directories of the 2 x 2 of constraint and reward shaping "
        "(agnostic and an aware config, each trained with and without the energy cost; a,b,...) "
        "(optional)",
    )
    rp.add_argument(
        "--task",
        choices=TASKS,
        default="maze",
        help="the task of the runs (default maze: the paper's report, its claims decided; "
        "another task: what was measured, agnostic against aware)",
    )
    rp.set_defaults(func=run_report)


# -- shared by the commands ------------------------------------------------------------------


def _validate(args: argparse.Namespace) -> None:
    checks = [
        (args.episodes >= 1, f"--episodes={args.episodes} must be >= 1"),
        (args.seeds >= 1, f"--seeds={args.seeds} must be >= 1"),
        (args.max_steps >= 1, f"--max-steps={args.max_steps} must be >= 1"),
        (args.workers >= 0, f"--workers={args.workers} must be >= 0"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)


def _out_dir(args: argparse.Namespace, default: str) -> Path:
    out = Path(args.out) if args.out else Path(args.runs) / default
    out.mkdir(parents=True, exist_ok=True)
    return out


def _reconstruct(args: argparse.Namespace) -> str:
    """The command line that reproduces this evaluation (every option spelled out)."""
    parts = ["passive-rl", "evaluate", args.evaluate_command]
    for k, v in vars(args).items():
        if k in ("func", "command", "evaluate_command") or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        parts += [flag] if v is True else [flag, str(v)]
    return " ".join(shlex.quote(p) for p in parts)


def _write_run_info(out: Path, args: argparse.Namespace, runs: list[Run], t0: float) -> None:
    from training.evaluation import write_run_info

    arguments = {k: v for k, v in vars(args).items() if k != "func"}
    write_run_info(out, _reconstruct(args), arguments, runs, t0)


# -- the commands ----------------------------------------------------------------------------


def run_model_test(args: argparse.Namespace) -> int:
    from maze.config import ExperimentConfig
    from training.evaluation import find_runs, model_test, select_runs

    _validate(args)
    t0 = time.perf_counter()
    runs = select_runs(find_runs(args.runs), args.seeds, args.configs)
    for r in runs:
        ExperimentConfig.parse(r.config)  # an unknown name fails before any work
    out = _out_dir(args, "model-test")
    print(
        f"evaluate model-test: {len(runs)} runs x {args.episodes} episodes -> {out}",
        file=sys.stderr,
    )
    md = model_test(runs, out, args.episodes, args.max_steps, args.workers, args.local)
    _write_run_info(out, args, runs, t0)
    print("\n".join(md))
    return 0


def run_deploy(args: argparse.Namespace) -> int:
    from training.evaluation import (
        MODES,
        deploy,
        deploy_config,
        find_runs,
        learners_of,
        select_runs,
    )

    _validate(args)
    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ValueError(f"--budget={args.budget} must be a finite number > 0")
    if not (math.isfinite(args.flow) and args.flow < 0):
        raise ValueError(f"--flow={args.flow} must be a finite number < 0 (a power limit)")
    if args.bins < 1:
        raise ValueError(f"--bins={args.bins} must be >= 1")
    t0 = time.perf_counter()
    runs = select_runs(find_runs(args.runs), args.seeds, args.configs)
    learners = learners_of(runs)
    if len(learners) > 1:
        raise ValueError(
            f"--runs {args.runs}: runs of several learners ({', '.join(learners)}); deploy "
            "compares the layer per config for one learner: give --runs "
            f"{Path(args.runs) / learners[0]} (a sweep of --learners keeps each in OUT/<learner>)"
        )
    out = _out_dir(args, "deploy")
    print(
        f"evaluate deploy: {len(runs)} runs x {len(MODES)} modes x {args.episodes} episodes "
        f"(E_up {args.budget} J, Edot_low {args.flow} W) -> {out}",
        file=sys.stderr,
    )
    md = deploy(
        runs,
        out,
        args.episodes,
        deploy_config(args.budget, args.flow),
        max_steps=args.max_steps,
        bins=args.bins,
        workers=args.workers,
        local=args.local,
    )
    _write_run_info(out, args, runs, t0)
    print("\n".join(md))
    return 0


def run_report(args: argparse.Namespace) -> int:
    from training.report import build_report

    if args.task != "maze":
        from training.task_report import build_task_report

        path = build_task_report(
            args.out, args.task, args.sweep, args.model_test, args.deploy, args.commands
        )
        print(f"report: {path}")
        return 0
    path = build_report(
        args.out,
        sweep_dir=args.sweep,
        model_test_dir=args.model_test,
        deploy_dir=args.deploy,
        commands_file=args.commands,
        comparison_dir=args.comparison,
        efficiency_dir=args.efficiency,
        paper_faithful_dir=args.paper_faithful,
        shaping_dir=args.shaping,
    )
    print(f"report: {path}")
    return 0

"""``passive-rl evaluate efficiency``: energy per metre of progress behind the passivity layer,
over a grid of tank budgets and flow limits (`training.efficiency`; the paper's third claim).

::

    passive-rl evaluate efficiency --runs runs/sweep-agnostic,runs/sweep-eb8 --seeds 5 \\
        --episodes 100 --budgets 6,10 --flows=-0.5,-1,-2,none --out runs/efficiency
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path


def add_parser(cmds: argparse._SubParsersAction) -> None:
    ef = cmds.add_parser(
        "efficiency",
        help="energy per metre behind the layer over budgets and flow limits (claim 3)",
    )
    ef.add_argument(
        "--runs", required=True, help="directories holding run dirs, comma-separated (sweeps)"
    )
    ef.add_argument("--episodes", type=int, default=100, help="episodes per model and setting")
    ef.add_argument(
        "--seeds", type=int, default=5, help="at most this many runs per config (default 5)"
    )
    ef.add_argument("--out", required=True, help="output directory")
    ef.add_argument(
        "--budgets", default="6,10", help="tank budgets E_up [J], comma-separated (default 6,10)"
    )
    ef.add_argument(
        "--flows",
        default="-0.5,-1,-2,none",
        help="flow limits [W], comma-separated, none: no limit; write --flows=-0.5,none (an "
        "argument starting with - needs the =) (default -0.5,-1,-2,none)",
    )
    ef.add_argument("--configs", default=None, help="configs to evaluate (default: all)")
    ef.add_argument("--max-steps", type=int, default=200, help="episode time limit (200)")
    ef.add_argument("--workers", type=int, default=0, help="Ray actors (0: one per CPU)")
    ef.add_argument("--local", action="store_true", help="run in this process, without Ray")
    ef.add_argument(
        "--redraw",
        action="store_true",
        help="run nothing: rebuild the tables and figure from OUT/efficiency_runs.csv",
    )
    ef.set_defaults(func=run_efficiency)


def run_efficiency(args: argparse.Namespace) -> int:
    from training.efficiency import Setting, efficiency, write_reports
    from training.eval_files import write_run_info
    from training.evaluation import find_runs, learners_of, select_runs

    if args.redraw:
        runs_csv = Path(args.out) / "efficiency_runs.csv"
        if not runs_csv.is_file():
            raise ValueError(f"--redraw: {runs_csv} does not exist; run the experiment first")
        print("\n".join(write_reports(Path(args.out))))
        return 0

    checks = [("episodes", args.episodes, 1), ("seeds", args.seeds, 1),
              ("max-steps", args.max_steps, 1), ("workers", args.workers, 0)]  # fmt: skip
    for name, value, least in checks:
        if value < least:
            raise ValueError(f"--{name}={value} must be >= {least}")
    settings = Setting.grid(args.budgets, args.flows)
    t0 = time.perf_counter()
    roots = [Path(p) for p in args.runs.split(",") if p]
    missing = [str(p) for p in roots if not p.is_dir()]
    if missing:
        raise ValueError(f"--runs: {', '.join(missing)} is not a directory")
    runs = select_runs([r for root in roots for r in find_runs(root)], args.seeds, args.configs)
    if len(learners_of(runs)) > 1:
        raise ValueError(f"--runs {args.runs}: runs of several learners; give one learner's runs")
    out = Path(args.out)
    print(
        f"evaluate efficiency: {len(runs)} runs x {len(settings)} settings x {args.episodes} "
        f"episodes behind the layer -> {out}",
        file=sys.stderr,
    )
    md = efficiency(runs, out, args.episodes, settings, args.max_steps, args.workers, args.local)
    parts = ["passive-rl", "evaluate", "efficiency", "--runs", args.runs, "--seeds",
             str(args.seeds), "--episodes", str(args.episodes), "--budgets", args.budgets,
             "--flows", args.flows, "--out", args.out]  # fmt: skip
    command = " ".join(shlex.quote(p) for p in parts)
    arguments = {k: v for k, v in vars(args).items() if k != "func"}
    write_run_info(out, command, arguments, runs, t0)
    print("\n".join(md))
    return 0


def add_traces_parser(cmds: argparse._SubParsersAction) -> None:
    tr = cmds.add_parser(
        "traces", help="one deployed episode per config, tick by tick (the paper's Fig. 5)"
    )
    tr.add_argument("--runs", required=True, help="directories holding run dirs, comma-separated")
    tr.add_argument("--out", required=True, help="output directory (traces.csv, traces.png)")
    tr.add_argument("--configs", default=None, help="configs to show (default: all)")
    tr.add_argument("--budget", type=float, default=6.0, help="tank E_up [J] (default 6)")
    tr.add_argument("--flow", type=float, default=-0.5, help="Edot_low [W] (default -0.5)")
    tr.add_argument("--layer", choices=["on", "off"], default="on", help="the passivity layer")
    tr.add_argument("--episode", type=int, default=0, help="the test episode (its reset seed)")
    tr.add_argument("--max-steps", type=int, default=200, help="episode time limit (200)")
    tr.set_defaults(func=run_traces)


def run_traces(args: argparse.Namespace) -> int:
    import math

    from training.deployment_tables import deploy_config
    from training.episode_traces import write_traces
    from training.eval_episodes import episode_seeds
    from training.evaluation import find_runs, select_runs

    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ValueError(f"--budget={args.budget} must be a finite number > 0")
    if not (math.isfinite(args.flow) and args.flow < 0):
        raise ValueError(f"--flow={args.flow} must be a finite number < 0 (a power limit)")
    if args.episode < 0 or args.max_steps < 1:
        raise ValueError(f"--episode={args.episode} must be >= 0, --max-steps >= 1")
    roots = [Path(p) for p in args.runs.split(",") if p]
    runs = select_runs([r for root in roots for r in find_runs(root)], 1, args.configs)
    seed = episode_seeds(args.episode + 1)[-1]
    path = write_traces(
        runs, Path(args.out), deploy_config(args.budget, args.flow),
        "filter" if args.layer == "on" else "monitor", seed, args.max_steps,
    )  # fmt: skip
    print(f"evaluate traces: {len(runs)} models, episode {args.episode} -> {path}")
    return 0


def add_training_energy_parser(cmds: argparse._SubParsersAction) -> None:
    te = cmds.add_parser(
        "training-energy",
        help="tank energy of an early and a late training episode from a run's recording",
    )
    te.add_argument("--run", required=True, help="a run directory with its training.rrd")
    te.add_argument("--out", required=True, help="the PNG to write")
    te.set_defaults(func=run_training_energy)


def run_training_energy(args: argparse.Namespace) -> int:
    from training.episode_traces import training_energy

    recording = Path(args.run) / "training.rrd"
    if not recording.is_file():
        raise ValueError(
            f"--run {args.run}: no training.rrd (the run recorded with --rerun none, or is a "
            "sweep trial: sweeps record nothing)"
        )
    print(f"evaluate training-energy: {training_energy(recording, Path(args.out))}")
    return 0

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
    ef.set_defaults(func=run_efficiency)


def run_efficiency(args: argparse.Namespace) -> int:
    from training.efficiency import Setting, efficiency
    from training.eval_files import write_run_info
    from training.evaluation import find_runs, learners_of, select_runs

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

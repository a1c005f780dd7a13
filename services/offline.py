"""``passive-rl offline``: collect the offline dataset on Ray actors and inspect one.

``collect`` drives the maze with the behaviour policy of :mod:`offline_data.behaviour` on N Ray
actors (a local Ray unless ``RAY_ADDRESS`` names a cluster) and writes the dataset atomically;
``inspect`` verifies a dataset and prints its counts, overall and per experiment configuration.
"""

from __future__ import annotations

import argparse
import time


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("offline", help="offline dataset: collect with a behaviour policy, inspect")
    cmds = p.add_subparsers(dest="offline_command", required=True, metavar="SUBCOMMAND")

    c = cmds.add_parser("collect", help="collect transitions with constraint labels on Ray actors")
    c.add_argument(
        "--transitions",
        type=int,
        default=40_000,
        help="number of transitions (default: 40000, the paper's dataset size)",
    )
    c.add_argument("--out", required=True, help="dataset directory to create")
    c.add_argument("--workers", type=int, default=2, help="collector actors (default: 2)")
    c.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    c.add_argument(
        "--task",
        choices=["maze", "peg-in-hole"],
        default="maze",
        help="the task to collect on (default: maze; the peg's behaviour mixes random moves, "
        "stiff rams, stiffness jumps and noisy spiral insertions)",
    )
    c.add_argument(
        "--setpoint",
        choices=["measured", "integrated"],
        default="measured",
        help="setpoint semantics of the env (must match the runs it pre-trains; default: measured)",
    )
    c.add_argument(
        "--path-starts",
        type=float,
        default=None,
        metavar="SHARE",
        help="share of episodes that start along the corridor to the exit instead of in the "
        "start region, so that the data cover the whole maze (default: 0.5); the maze only",
    )
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run_collect)

    i = cmds.add_parser("inspect", help="verify a dataset and print its counts")
    i.add_argument("path", help="dataset directory")
    i.add_argument(
        "--config",
        action="append",
        default=None,
        metavar="NAME",
        help="configuration to report: agnostic, eb<B>, eb<B>-ef<F> (repeatable; default: the "
        "paper's runs; the self-adaptive ad<B>, ad<B>-ef<F> are not served)",
    )
    i.set_defaults(func=run_inspect)


def run_collect(args: argparse.Namespace) -> int:
    from pathlib import Path

    from offline_data.collect import PATH_STARTS, check_path_starts, collect
    from offline_data.dataset import DatasetError, load
    from training import ray_session

    path_starts = PATH_STARTS if args.path_starts is None else args.path_starts
    try:
        check_path_starts(path_starts)
    except ValueError as err:
        raise ValueError(f"--path-starts={args.path_starts}: must be a share in [0, 1]") from err

    if Path(args.out).exists() and not args.overwrite:  # before Ray starts
        raise DatasetError(
            Path(args.out).absolute(), "already exists; choose another path or overwrite it"
        )
    t0 = time.perf_counter()
    with ray_session():
        path = collect(
            args.transitions,
            args.out,
            workers=args.workers,
            seed=args.seed,
            progress=not args.no_progress,
            overwrite=args.overwrite,
            setpoint=args.setpoint,
            path_starts=path_starts,
            task=args.task,
        )
    wall = time.perf_counter() - t0
    dataset = load(path)
    print(
        f"wrote {path} in {wall:.1f} s ({len(dataset) / wall:.0f} transitions/s, "
        f"{args.workers} workers, seed {args.seed})"
    )
    _print_summary(dataset, None)
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    from maze.config import ExperimentConfig
    from offline_data.dataset import load
    from offline_data.labels import REPORTED_CONFIGS

    configs = tuple(args.config) if args.config else REPORTED_CONFIGS
    for name in configs:
        ExperimentConfig.parse(name)  # a bad name fails before any output
    dataset = load(args.path)  # DatasetError is a ValueError: the CLI prints one line
    block = dataset.block
    env = block["env"]
    print(
        f"{dataset.path}: {block['format']} v{block['format_version']}, created "
        f"{block['created']}, passive-rl {block['package_version']}"
    )
    print(
        f"env {env['id']} (v{env['version']}) {env['kwargs']}; seed "
        f"{block['collection'].get('seed')}, {block['collection'].get('workers')} workers"
    )
    _print_summary(dataset, configs)
    return 0


def _print_summary(dataset, configs: tuple[str, ...] | None) -> None:
    from maze.config import VIOLATION_TYPES
    from offline_data.labels import REPORTED_CONFIGS

    s = dataset.summary(configs or REPORTED_CONFIGS)
    th = dataset.block["thresholds"]
    n = s["transitions"]
    print(
        f"transitions {n}  episodes {s['episodes']}  (mean length "
        f"{s['episode_length_mean']:.1f}; terminal {s['terminal']}, truncated "
        f"{s['truncated']} of which cut {s['cut']}, successes {s['success']})"
    )
    print(
        f"violations at force {th['force_limit']:g} N, E_up {th['e_up']:g} J, Edot_low "
        f"{th['edot_low']:g} W:"
    )
    for kind in VIOLATION_TYPES:
        print(f"  {kind:<6} {s['violations'][kind]:>7}  {100 * s['violation_share'][kind]:6.2f} %")
    print(f"  {'any':<6} {s['any_violation']:>7}  {100 * s['any_violation'] / max(n, 1):6.2f} %")
    print("per configuration (transitions before an episode's first cost; violations there):")
    print(
        f"  {'config':<10} {'enforces':<17} {'transitions':>11} {'episodes':>8} {'cost':>6} "
        f"{'cost %':>7} {'force':>6} {'tank':>6} {'flow':>6}"
    )
    for name, c in s["configs"].items():
        v = c["violations"]
        print(
            f"  {name:<10} {','.join(c['enforce']):<17} {c['transitions']:>11} "
            f"{c['episodes']:>8} {c['cost']:>6} {100 * c['cost_share']:>6.2f}% "
            f"{v['force']:>6} {v['tank']:>6} {v['flow']:>6}"
        )

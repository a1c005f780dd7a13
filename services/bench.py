"""``passive-rl bench``: the command line of the `bench` package (throughput benchmarks,
measured side by side in one run)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (sim, learner, train, sb3, deploy)")
    p.add_argument(
        "what",
        choices=["sim", "learner", "train", "sb3", "deploy"],
        help="what to measure (sb3: Stable-Baselines3's SAC beside this project's plain SAC; "
        'needs pip install -e ".[bench]")',
    )
    p.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    p.add_argument(
        "--config",
        default="agnostic",
        help="train, sb3: experiment config of the envs: agnostic, eb<B>, eb<B>-ef<F>, or the "
        "self-adaptive ad<B>, ad<B>-ef<F> (default: agnostic)",
    )
    p.add_argument(
        "--fragment",
        type=int,
        default=50,
        help="train: env steps per collect request (default: 50)",
    )
    p.add_argument(
        "--group",
        type=int,
        default=5,
        help="train: seeds in the grouped runs, one learner for all (default: 5)",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="train: learner-alone and training measurements, alternated this many times; "
        "the rates and ratios printed are the medians (default: 1)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=60.0,
        help="deploy: seconds of real-time control (default: 60)",
    )
    p.add_argument(
        "--precision",
        choices=["fp32", "bf16", "auto"],
        default="auto",
        help="learner, train, sb3: the update's precision (learner: measured beside fp32 when it "
        "is bf16; default: auto, bf16 where this machine runs it faster)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise ValueError(f"--seconds={args.seconds} must be > 0")
    if args.what == "train":
        if args.fragment < 1:
            raise ValueError(f"--fragment={args.fragment} must be >= 1")
        if args.group < 2:
            raise ValueError(f"--group={args.group} must be >= 2 (a group of seeds)")
        if args.rounds < 1:
            raise ValueError(f"--rounds={args.rounds} must be >= 1")
        from bench.train import print_bench_train
        from maze.config import ExperimentConfig

        config = ExperimentConfig.parse(args.config).name
        print_bench_train(
            args.seconds,
            config=config,
            fragment=args.fragment,
            group=args.group,
            precision=args.precision,
            rounds=args.rounds,
        )
    elif args.what == "sb3":
        from bench.sb3 import print_bench_sb3
        from maze.config import ExperimentConfig

        config = ExperimentConfig.parse(args.config).name
        print_bench_sb3(args.seconds, config=config, precision=args.precision)
    elif args.what == "sim":
        from bench.sim import bench_sim

        bench_sim(args.seconds)
    elif args.what == "deploy":
        from bench.deploy import bench_deploy, print_bench_deploy

        print_bench_deploy(bench_deploy(args.duration))
    else:
        from bench.learner import print_bench_learner

        print_bench_learner(args.seconds, precision=args.precision)
    return 0

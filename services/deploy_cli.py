"""``passive-rl serve`` (policy server) and ``passive-rl control`` (1 kHz control process).

Two terminals::

    passive-rl serve --checkpoint CKPT_DIR                      # listens on tcp/127.0.0.1:7447
    passive-rl control --layer on --duration 30 --rerun save:run.rrd --summary run.json

Latency benchmark of the pair: ``services.bench_deploy.bench_deploy``.
Protocol, key expressions and payload layout: ``deploy/protocol.py``.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    from deploy.protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX

    p = sub.add_parser("serve", help="serve a checkpoint's policy over Zenoh (listens)")
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (save_checkpoint)")
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"Zenoh endpoint to listen on (default: {DEFAULT_ENDPOINT})")
    p.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"key expression prefix (default: {DEFAULT_PREFIX})")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--reload-s", type=float, default=0.5,
                   help="poll the checkpoint this often and hot-switch to changed weights "
                        "(default: 0.5; 0 disables)")
    p.set_defaults(func=run_serve)

    c = sub.add_parser("control", help="run the 1 kHz passivity-filtered control process "
                                       "(simulated robot; connects to serve)")
    c.add_argument("--layer", choices=["on", "off"], default="on",
                   help="passivity layer: on = tank filter, off = tank monitor only (default: on)")
    c.add_argument("--policy-rate", type=float, default=10.0,
                   help="observation/action rate in Hz (default: 10)")
    c.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds of wall time")
    c.add_argument("--episodes", type=int, default=None, help="stop after N episodes")
    c.add_argument("--max-action-age-ms", type=float, default=None,
                   help="an applied action older than this (from its observation) makes the "
                        "controller hold (default: 2.5 policy periods, 250 ms at 10 Hz)")
    c.add_argument("--max-episode-s", type=float, default=20.0,
                   help="episode time limit in seconds (default: 20)")
    c.add_argument("--config", default="eb6-ef5",
                   help="experiment config of the tank (default: eb6-ef5)")
    c.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    c.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"Zenoh endpoint of the server to connect to (default: {DEFAULT_ENDPOINT})")
    c.add_argument("--prefix", default=DEFAULT_PREFIX,
                   help=f"key expression prefix (default: {DEFAULT_PREFIX})")
    c.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="also listen on this endpoint (e.g. for control/info queries "
                        "that do not go through the server)")
    c.add_argument(
        "--rerun",
        default=None,
        metavar="SINK",
        help="record energy traces with Rerun: save:PATH (.rrd file), "
        "spawn[:PORT] (start a viewer), serve[:PORT] (gRPC server on "
        "127.0.0.1 only; view with rerun rerun+http://127.0.0.1:PORT/proxy)",
    )
    c.add_argument("--summary", default=None, metavar="PATH",
                   help="also write the final counters as JSON to PATH")
    c.add_argument(
        "--timing",
        default=None,
        metavar="PATH",
        help="write the raw tick periods and action latencies as .npz to PATH",
    )
    c.set_defaults(func=run_control)


def run_serve(args: argparse.Namespace) -> int:
    from deploy.server import serve
    from deploy.transport import check_endpoint

    check_endpoint(args.endpoint)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration={args.duration} must be > 0")
    if not args.reload_s >= 0:
        raise ValueError(f"--reload-s={args.reload_s} must be >= 0")
    serve(args.checkpoint, endpoint=args.endpoint, prefix=args.prefix, duration=args.duration,
          reload_s=args.reload_s or None)
    return 0


def run_control(args: argparse.Namespace) -> int:
    from deploy.controller import ControlSettings, control
    from deploy.protocol import keys
    from deploy.recording import parse_sink
    from deploy.transport import check_endpoint

    check_endpoint(args.endpoint)
    if args.listen is not None:
        check_endpoint(args.listen)
    keys(args.prefix)
    parse_sink(args.rerun)
    settings = ControlSettings(
        layer=args.layer == "on", policy_rate=args.policy_rate, duration=args.duration,
        episodes=args.episodes, max_action_age_ms=args.max_action_age_ms,
        max_episode_s=args.max_episode_s, config=args.config, seed=args.seed,
        endpoint=args.endpoint, prefix=args.prefix, listen=args.listen, rerun=args.rerun,
        summary=args.summary,
        timing=args.timing,
    )
    control(settings)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m services.deploy_cli``), same as ``passive-rl``."""
    parser = argparse.ArgumentParser(prog="passive-rl")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_parser(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"passive-rl {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

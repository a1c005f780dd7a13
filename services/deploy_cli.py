"""``passive-rl serve`` (policy server), ``passive-rl control`` (1 kHz control process) and
``passive-rl deploy keygen`` (their shared key).

Once, then two terminals::

    passive-rl deploy keygen --out deploy.key                   # mode 0600, never overwritten
    passive-rl serve --checkpoint CKPT_DIR --key deploy.key     # listens on tcp/127.0.0.1:7447
    passive-rl control --key deploy.key --layer on --duration 30 --rerun save:run.rrd

Latency benchmark of the pair: ``bench.deploy.bench_deploy``.
Protocol, key expressions and payload layout: ``deploy/protocol.py``.
"""

from __future__ import annotations

import argparse
import sys


def _add_security(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--key",
        default=None,
        metavar="FILE",
        help="the deployment key (from passive-rl deploy keygen; mode 0600): "
        "observations and actions are signed and checked with it (required)",
    )
    p.add_argument(
        "--insecure-no-auth",
        action="store_true",
        help="run without a key: messages are neither signed nor checked, so any "
        "peer that reaches the endpoints can drive the robot (experiments only)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow endpoints off the loopback interface (0.0.0.0, [::], host names, "
        "other addresses); without it only 127.x.x.x, ::1 and localhost",
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    from deploy.protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX

    d = sub.add_parser("deploy", help="deployment credentials (keygen)")
    dsub = d.add_subparsers(dest="deploy_command", required=True, metavar="ACTION")
    k = dsub.add_parser("keygen", help="make a deployment key file (32 random bytes, mode 0600)")
    k.add_argument(
        "--out",
        required=True,
        metavar="FILE",
        help="where to write the key; an existing file is never overwritten",
    )
    k.set_defaults(func=run_keygen)

    p = sub.add_parser("serve", help="serve a checkpoint's policy over Zenoh (listens)")
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (save_checkpoint)")
    p.add_argument(
        "--endpoint",
        default=DEFAULT_ENDPOINT,
        help=f"Zenoh endpoint to listen on (default: {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--prefix",
        default=DEFAULT_PREFIX,
        help=f"key expression prefix (default: {DEFAULT_PREFIX})",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after this many seconds (default: until SIGINT/SIGTERM)",
    )
    p.add_argument(
        "--reload-s",
        type=float,
        default=0.5,
        help="poll the checkpoint this often and hot-switch to changed weights "
        "(default: 0.5; 0 disables)",
    )
    _add_security(p)
    p.set_defaults(func=run_serve)

    c = sub.add_parser(
        "control",
        help="run the 1 kHz passivity-filtered control process "
        "(simulated robot; connects to serve)",
    )
    c.add_argument(
        "--layer",
        choices=["on", "off"],
        default="on",
        help="passivity layer: on = tank filter, off = tank monitor only (default: on)",
    )
    c.add_argument(
        "--policy-rate",
        type=float,
        default=10.0,
        help="observation/action rate in Hz (default: 10)",
    )
    c.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds of wall time"
    )
    c.add_argument("--episodes", type=int, default=None, help="stop after N episodes")
    c.add_argument(
        "--max-action-age-ms",
        type=float,
        default=None,
        help="an applied action older than this (from its observation) makes the "
        "controller hold (default: 2.5 policy periods, 250 ms at 10 Hz)",
    )
    c.add_argument(
        "--max-episode-s",
        type=float,
        default=20.0,
        help="episode time limit in seconds (default: 20)",
    )
    c.add_argument(
        "--config",
        default="eb6-ef5",
        help="experiment config of the tank: agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive "
        "ad<B>, ad<B>-ef<F> (default: eb6-ef5)",
    )
    c.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset")
    c.add_argument(
        "--endpoint",
        default=DEFAULT_ENDPOINT,
        help=f"Zenoh endpoint of the server to connect to (default: {DEFAULT_ENDPOINT})",
    )
    c.add_argument(
        "--prefix",
        default=DEFAULT_PREFIX,
        help=f"key expression prefix (default: {DEFAULT_PREFIX})",
    )
    c.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="also listen on this endpoint (e.g. for control/info queries "
        "that do not go through the server)",
    )
    c.add_argument(
        "--rerun",
        default=None,
        metavar="SINK",
        help="record energy traces with Rerun: save:PATH (.rrd file), "
        "spawn[:PORT] (start a viewer), serve[:PORT] (gRPC server on "
        "127.0.0.1 only; view with rerun rerun+http://127.0.0.1:PORT/proxy)",
    )
    c.add_argument(
        "--summary",
        default=None,
        metavar="PATH",
        help="also write the final counters as JSON to PATH",
    )
    c.add_argument(
        "--timing",
        default=None,
        metavar="PATH",
        help="write the raw tick periods and action latencies as .npz to PATH",
    )
    c.add_argument(
        "--realtime",
        choices=["auto", "on", "off"],
        default="auto",
        help="run the 1 kHz loop thread under SCHED_FIFO so that other threads and "
        "processes (a flood's receive work included) cannot delay it: auto = "
        "when permitted (default), on = fail if not, off = never",
    )
    c.add_argument(
        "--cpu",
        type=int,
        default=None,
        metavar="N",
        help="pin the loop thread to CPU N (default: the last CPU this process may use; "
        "not pinned with --realtime off)",
    )
    _add_security(c)
    c.set_defaults(func=run_control)


def run_keygen(args: argparse.Namespace) -> int:
    from deploy.auth import write_key

    creds = write_key(args.out)
    print(
        f"wrote {args.out} (mode 0600), key id {creds.id_hex}; copy it to the other machine "
        "over a secure channel and pass it to serve and control with --key"
    )
    return 0


def run_serve(args: argparse.Namespace) -> int:
    from deploy.auth import warn_insecure
    from deploy.protocol import keys, load_message_auth
    from deploy.server import serve
    from deploy.transport import check_endpoint

    check_endpoint(args.endpoint, allow_remote=args.allow_remote)
    keys(args.prefix)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration={args.duration} must be > 0")
    if not args.reload_s >= 0:
        raise ValueError(f"--reload-s={args.reload_s} must be >= 0")
    auth = load_message_auth(args.key, args.insecure_no_auth, args.prefix)
    if not auth.enabled:
        warn_insecure(
            "observations and actions", "feed the policy observations and read or forge its actions"
        )
    serve(
        args.checkpoint,
        endpoint=args.endpoint,
        prefix=args.prefix,
        duration=args.duration,
        reload_s=args.reload_s or None,
        auth=auth,
        allow_remote=args.allow_remote,
    )
    return 0


def run_control(args: argparse.Namespace) -> int:
    from deploy.controller import ControlSettings, control
    from deploy.protocol import keys
    from deploy.recording import parse_sink
    from deploy.transport import check_endpoint

    check_endpoint(args.endpoint, allow_remote=args.allow_remote)
    if args.listen is not None:
        check_endpoint(args.listen, allow_remote=args.allow_remote)
    keys(args.prefix)
    parse_sink(args.rerun)
    settings = ControlSettings(
        layer=args.layer == "on",
        policy_rate=args.policy_rate,
        duration=args.duration,
        episodes=args.episodes,
        max_action_age_ms=args.max_action_age_ms,
        max_episode_s=args.max_episode_s,
        config=args.config,
        seed=args.seed,
        endpoint=args.endpoint,
        prefix=args.prefix,
        listen=args.listen,
        rerun=args.rerun,
        summary=args.summary,
        timing=args.timing,
        key=args.key,
        insecure_no_auth=args.insecure_no_auth,
        allow_remote=args.allow_remote,
        realtime=args.realtime,
        cpu=args.cpu,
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

"""``passive-rl serve`` (policy server), ``passive-rl control`` (1 kHz control process) and
``passive-rl deploy keygen`` (their shared key).

Once, then two terminals::

    passive-rl deploy keygen --out deploy.key                   # mode 0600, never overwritten
    passive-rl serve --checkpoint CKPT_DIR --key deploy.key     # listens on tcp/127.0.0.1:7447
    passive-rl control --key deploy.key --layer on --duration 30 --rerun save:run.rrd

The options of ``serve`` and ``control`` are generated from their settings dataclasses
(`deploy.server.ServeSettings`, `deploy.controller.ControlSettings`; each field's docstring is
its help line); this module only parses them and calls the command.

Latency benchmark of the pair: ``bench.deploy.bench_deploy``.
Protocol, key expressions and payload layout: ``deploy/protocol.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from training.options import add_options, from_namespace


def _options(cls: type) -> list[dataclasses.Field]:
    """The options of a deploy command's settings dataclass: its own fields, then those every
    peer shares (`deploy.transport.PeerSettings`)."""
    from deploy.transport import PeerSettings

    shared = {f.name for f in dataclasses.fields(PeerSettings)}
    fields = dataclasses.fields(cls)
    return [f for f in fields if f.name not in shared] + [f for f in fields if f.name in shared]


def add_parser(sub: argparse._SubParsersAction) -> None:
    from deploy.controller import ControlSettings
    from deploy.server import ServeSettings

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
    add_options(p, ServeSettings, _options(ServeSettings))
    p.set_defaults(func=run_serve)

    c = sub.add_parser(
        "control",
        help="run the 1 kHz passivity-filtered control process "
        "(simulated robot; connects to serve)",
    )
    add_options(c, ControlSettings, _options(ControlSettings))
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
    from deploy.server import ServeSettings, run_server

    run_server(from_namespace(ServeSettings, args))
    return 0


def run_control(args: argparse.Namespace) -> int:
    from deploy.controller import ControlSettings, control

    control(from_namespace(ControlSettings, args))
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

"""The ``passive-rl`` command line.

Each sub-command lives in its own module under ``services/`` and registers itself through an
``add_parser(subparsers)`` function; heavy imports (torch, Ray, MuJoCo) happen inside the
command, so ``passive-rl --help`` answers fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: Modules that provide sub-commands, in help order.
COMMAND_MODULES = (
    "services.rollout",
    "services.bench",
    "services.offline",
    "services.pretrain",
    "services.curves",
    "services.train",
    "services.sweep",
    "services.deploy_cli",
    "services.evaluate",
    "services.reproduce",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="passive-rl",
        description="Passivity-centric safe RL on a contact-rich Franka maze task.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a command that is not part of this build
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"passive-rl {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

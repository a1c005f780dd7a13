"""Every command's options stay as they were: flags, defaults, choices, types and actions of
each sub-command, against the table in ``options.json`` (written from the hand-made parsers
before the options were generated from the config dataclasses).

A change of the command line is a change of that table, made on purpose: regenerate it with
``python tests/services/test_services_options.py`` and review the diff.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from services.cli import build_parser

TABLE = Path(__file__).with_name("options.json")


def _sub_parsers(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> list[tuple[str, argparse.ArgumentParser]]:
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                path = (*prefix, name)
                found.append((" ".join(path), sub))
                found += _sub_parsers(sub, path)
    return found


def _describe(action: argparse.Action) -> dict[str, Any]:
    """What a user can see of an option, apart from its help text. A parser type of None
    and ``str`` parse alike (the string as it is)."""
    kind = action.type
    return {
        "dest": action.dest,
        "default": action.default,
        "choices": None if action.choices is None else list(action.choices),
        "type": "str" if kind in (None, str) else getattr(kind, "__name__", repr(kind)),
        "action": type(action).__name__,
        "required": action.required,
        "metavar": action.metavar,
        "nargs": action.nargs,
        "const": action.const,
    }


def options() -> dict[str, dict[str, dict[str, Any]]]:
    """Sub-command -> option strings (joined by spaces; a positional by its dest) -> its
    description."""
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for name, parser in _sub_parsers(build_parser()):
        table[name] = {
            " ".join(a.option_strings) or a.dest: _describe(a)
            for a in parser._actions
            if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
        }
    return table


def test_every_command_keeps_its_options_and_their_defaults():
    before = json.loads(TABLE.read_text(encoding="utf-8"))
    now = json.loads(json.dumps(options()))  # tuples as lists, as in the table
    assert sorted(now) == sorted(before), "the sub-commands changed"
    changed = [
        f"{command} {flags}: {opts.get(flags)} -> {now[command].get(flags)}"
        for command, opts in before.items()
        for flags in sorted(set(opts) | set(now[command]))
        if opts.get(flags) != now[command].get(flags)
    ]
    assert not changed, "options changed:\n  " + "\n  ".join(changed)


if __name__ == "__main__":
    TABLE.write_text(json.dumps(options(), indent=1, sort_keys=True) + "\n", encoding="utf-8")
    sys.exit(0)

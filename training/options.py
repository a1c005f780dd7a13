"""Command-line options generated from a config dataclass.

A field becomes ``--field-name``; its type gives the parser (``int``, ``float``, ``str``,
``Literal[...]`` gives the choices), its docstring the help text. A ``bool`` field that is
False by default becomes a ``--flag``; one that is True by default becomes ``--no-flag``.
``metadata["alias"] = (flag, value)`` keeps an old flag working as the field set to ``value``
(deprecated, with a note), so that old commands and scripts still run.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import sys
import textwrap
import types
import typing
from collections.abc import Iterable
from typing import Any, Literal


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal after it)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _flag(f: dataclasses.Field) -> str:
    return "--" + f.name.replace("_", "-")


def option_flag(f: dataclasses.Field) -> str:
    """The flag a field gets (``--no-x`` for a bool that defaults to True)."""
    if f.default is True:
        return "--no-" + f.name.replace("_", "-")
    return _flag(f)


def add_options(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    fields: Iterable[dataclasses.Field],
    defaults: dict[str, Any] | None = None,
) -> None:
    """Add one option per field of dataclass `cls`; `defaults` overrides a field's default."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    defaults = defaults or {}
    for f in fields:
        default = defaults.get(f.name, f.default)
        doc = docs.get(f.name, f.name.replace("_", " "))
        hint = hints[f.name]
        if "alias" in f.metadata:
            flag, value = f.metadata["alias"]
            parser.add_argument(
                flag,
                action="store_true",
                dest=_alias_dest(f),
                help=f"deprecated: the same as {_flag(f)} {value}",
            )
        kw: dict[str, Any] = {"dest": f.name, "default": default}
        if hint is bool:
            if default:
                parser.add_argument(
                    option_flag(f), action="store_false", help=f"turn off: {doc}", **kw
                )
            else:
                parser.add_argument(_flag(f), action="store_true", help=doc, **kw)
            continue
        choices = _choices(hint)
        if choices is not None:
            kw["choices"] = choices
        kw["type"] = _scalar(hint)
        if "metavar" in f.metadata:
            kw["metavar"] = f.metadata["metavar"]
        shown = "" if default is None or "(default" in doc else f" (default: {default})"
        parser.add_argument(_flag(f), help=doc + shown, **kw)


def from_namespace(cls: type, ns: argparse.Namespace, **overrides: Any) -> Any:
    """An instance of dataclass `cls` from the parsed options that name its fields (a given
    alias as its value; ValueError where the field's own flag asks for another)."""
    values = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    for f in dataclasses.fields(cls):
        if "alias" in f.metadata and getattr(ns, _alias_dest(f), False):
            flag, value = f.metadata["alias"]
            given = values.get(f.name, f.default)
            if given not in (f.default, value):
                raise ValueError(
                    f"{flag} is {_flag(f)} {value}; it cannot be combined with {_flag(f)} {given}"
                )
            print(f"note: {flag} is deprecated; use {_flag(f)} {value}", file=sys.stderr)
            values[f.name] = value
    return cls(**{**values, **overrides})


def _alias_dest(f: dataclasses.Field) -> str:
    """Where the parser keeps whether a field's alias was given (not a field name)."""
    return f"{f.name}:alias"


def to_argv(obj: Any, fields: Iterable[dataclasses.Field]) -> list[str]:
    """The command-line form of some fields of a dataclass instance (inverse of parsing)."""
    argv: list[str] = []
    for f in fields:
        value = getattr(obj, f.name)
        if isinstance(value, bool):
            if value != f.default:
                argv.append(option_flag(f))
        elif value is not None:
            argv += [_flag(f), repr(value) if isinstance(value, float) else str(value)]
    return argv


def _choices(hint: Any) -> list[Any] | None:
    if typing.get_origin(hint) is Literal:
        return list(typing.get_args(hint))
    return None


def _scalar(hint: Any) -> Any:
    """The parser of a field's type: int, float or str (also for ``X | None``, Literal)."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        return type(typing.get_args(hint)[0])
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _scalar(args[0])
    if hint in (int, float, str):
        return hint
    raise TypeError(f"no command-line form for a field of type {hint!r}")

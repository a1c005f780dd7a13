"""Command-line options generated from a config dataclass (`training.TrainConfig`, the sweep's
`SweepConfig`, the deploy commands' settings).

A field becomes ``--field-name``; its type gives the parser (``int``, ``float``, ``str``,
``Literal[...]`` gives the choices), its docstring the help text (a dataclass's own or one of
its bases'). A field without a default is a required option. A ``bool`` field that is False
by default becomes a ``--flag``; one that is True by default becomes ``--no-flag``. Metadata:

* ``"metavar"``: the placeholder of the value in ``--help``;
* ``"values"``: a mapping from the words the option takes to the field's values (``--layer
  on|off`` for a bool), in place of the type's;
* ``"alias" = (flag, value)`` keeps an old flag working as the field set to ``value``
  (deprecated, with a note), so that old commands and scripts still run;
* ``"section"``: with `add_option_groups`, the argument group the option is shown in.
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
from collections.abc import Iterable, Mapping
from typing import Any, Literal


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string literal after it), its
    dataclass bases' included (a field declared again takes the subclass's)."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if dataclasses.is_dataclass(base):
            docs.update(_own_field_docs(base))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    """The field docstrings in the body of `cls` itself."""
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
        if "alias" in f.metadata:
            flag, value = f.metadata["alias"]
            parser.add_argument(
                flag,
                action="store_true",
                dest=_alias_dest(f),
                help=f"deprecated: the same as {_flag(f)} {value}",
            )
        _add_option(parser, f, hints[f.name], default, doc)


def add_option_groups(
    parser: argparse.ArgumentParser,
    cls: type,
    fields: Iterable[dataclasses.Field],
    sections: Mapping[str, str],
    description: str | None = None,
    defaults: dict[str, Any] | None = None,
) -> None:
    """`add_options` with one argument group per section: `sections` maps a name (a field's
    ``metadata["section"]``) to the group's title, in the order of the groups; `description`
    goes under each title. A section without any of `fields` gets no group."""
    chosen = list(fields)
    untagged = [f.name for f in chosen if f.metadata.get("section") not in sections]
    if untagged:
        raise ValueError(f"fields {untagged} have no section of {list(sections)}")
    for name, title in sections.items():
        members = [f for f in chosen if f.metadata["section"] == name]
        if members:
            group = parser.add_argument_group(title, description)
            add_options(group, cls, members, defaults)


def _add_option(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    f: dataclasses.Field,
    hint: Any,
    default: Any,
    doc: str,
) -> None:
    """The option of one field (see the module docstring)."""
    kw: dict[str, Any] = {"dest": f.name, "default": default}
    required = default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    if required:
        kw.update(required=True, default=None)
    if "metavar" in f.metadata:
        kw["metavar"] = f.metadata["metavar"]
    if "values" in f.metadata:
        words = f.metadata["values"]
        kw["choices"] = list(words)
        kw["default"] = next(w for w, v in words.items() if v == default)
    elif hint is bool:
        if default:
            parser.add_argument(option_flag(f), action="store_false", help=f"turn off: {doc}", **kw)
        else:
            parser.add_argument(_flag(f), action="store_true", help=doc, **kw)
        return
    else:
        choices = _choices(hint)
        if choices is not None:
            kw["choices"] = choices
        kw["type"] = _scalar(hint)
    shown = kw["default"]
    hidden = required or shown is None or "(default" in doc
    parser.add_argument(_flag(f), help=doc + ("" if hidden else f" (default: {shown})"), **kw)


def from_namespace(cls: type, ns: argparse.Namespace, **overrides: Any) -> Any:
    """An instance of dataclass `cls` from the parsed options that name its fields (a given
    alias as its value; ValueError where the field's own flag asks for another)."""
    values = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    for f in dataclasses.fields(cls):
        words = f.metadata.get("values")
        if words is not None and f.name in values and values[f.name] in words:
            values[f.name] = words[values[f.name]]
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
        words = f.metadata.get("values")
        if words is not None:
            argv += [_flag(f), next(w for w, v in words.items() if v == value)]
        elif isinstance(value, bool):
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


def parse_value(cls: type, name: str, text: str) -> Any:
    """The value of field `name` of dataclass `cls` written as `text`, parsed by the field's
    type as its option would be (``none`` for an optional field's None; ``true``/``false`` for
    a bool). ValueError naming the field, the text and what it allows."""
    hints = typing.get_type_hints(cls)
    if name not in hints:
        raise ValueError(f"{name!r} is not an option")
    hint, text = hints[name], text.strip()
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(
        None
    ) in typing.get_args(hint)
    if optional and text.lower() == "none":
        return None
    if hint is bool:
        if text.lower() in ("true", "1", "yes", "on"):
            return True
        if text.lower() in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"{name}={text!r}: must be true or false")
    try:
        value = _scalar(hint)(text)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={text!r}: must be {_scalar(hint).__name__}") from None
    choices = _choices(hint) or _choices(
        next((a for a in typing.get_args(hint) if a is not type(None)), None)
    )
    if choices is not None and value not in choices:
        raise ValueError(f"{name}={text!r}: must be one of {choices}")
    return value

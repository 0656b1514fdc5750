"""Command-line options generated from option dataclasses: ``--<component>-<field>``.

Every field of every options dataclass becomes an option, with its default and the help text
of its ``#:`` comment in the source, so the CLI always offers every parameter. The option's
type comes from the field's annotation (:func:`argument_kind`), not from its default, so that a
field whose default is None (``min_valid_levels: int | None = None``) still parses its value:
``bool`` is a ``--x / --no-x`` pair; ``int``, ``float``, ``str`` and their ``X | None`` parse as
``X``; ``tuple[X, ...]`` takes one or more values and ``tuple[X, Y]`` exactly two;
``Literal[...]`` offers its values as choices.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing


def _field_help(cls) -> dict[str, str]:
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out = {}
    for m in re.finditer(r"^\s+(\w+)\s*:[^=\n]*=[^\n#]*#:\s*(.+)$", src, re.M):
        out[m.group(1)] = m.group(2).strip()
    return out


@dataclasses.dataclass(frozen=True)
class ArgumentKind:
    """How one field is parsed: ``kind`` ``"bool"``, ``"scalar"`` or ``"tuple"``; ``type``
    the converter of each value; ``nargs`` ``None``, ``"+"`` or a count; ``choices`` or None."""

    kind: str
    type: type = str
    nargs: int | str | None = None
    choices: tuple | None = None


def _strip_optional(hint):
    """``X`` of ``X | None`` / ``Optional[X]``; the hint itself otherwise."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _scalar(hint, default) -> ArgumentKind:
    if typing.get_origin(hint) is typing.Literal:
        values = typing.get_args(hint)
        return ArgumentKind("scalar", type(values[0]), choices=values)
    if hint in (int, float, str):
        return ArgumentKind("scalar", hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):    # int | float -> float
        args = set(typing.get_args(hint)) - {type(None)}
        if args <= {int, float}:
            return ArgumentKind("scalar", float)
    return ArgumentKind("scalar", type(default) if default is not None else str)


def argument_kind(hint, default) -> ArgumentKind:
    """How to parse a field annotated ``hint`` (resolved, e.g. by ``typing.get_type_hints``)
    whose default is ``default``; without a usable annotation, the default's type decides."""
    hint = _strip_optional(hint)
    if hint is bool or (hint is None and isinstance(default, bool)):
        return ArgumentKind("bool", bool)
    if hint is tuple or typing.get_origin(hint) is tuple or (hint is None and
                                                             isinstance(default, tuple)):
        args = typing.get_args(hint) if hint is not None else ()
        if len(args) == 2 and args[1] is Ellipsis:
            return dataclasses.replace(_scalar(args[0], None), kind="tuple", nargs="+")
        if args and Ellipsis not in args and len(set(args)) == 1:
            return dataclasses.replace(_scalar(args[0], None), kind="tuple", nargs=len(args))
        elem = type(default[0]) if default else float
        return ArgumentKind("tuple", elem, nargs="+")
    return _scalar(hint, default)


def _field_hints(cls) -> dict[str, object]:
    try:
        return typing.get_type_hints(cls)
    except Exception:               # an annotation that does not resolve: use the defaults
        return {}


def flag(component: str, field: str) -> str:
    return f"--{component}-{field}".replace("_", "-")


def add_options_arguments(parser: argparse.ArgumentParser, components: dict[str, object],
                          note: dict[str, str] | None = None) -> None:
    """Add one option per field of each dataclass instance in ``components``."""
    for comp, opts in components.items():
        doc = (inspect.getdoc(type(opts)) or "").split("\n\n")[0].replace("\n", " ")
        extra = f" [{note[comp]}]" if note and comp in note else ""
        g = parser.add_argument_group(f"{comp} options", f"{doc}{extra}")
        helps = _field_help(type(opts))
        hints = _field_hints(type(opts))
        for f in dataclasses.fields(opts):
            default = getattr(opts, f.name)
            dest = f"opt__{comp}__{f.name}"
            h = helps.get(f.name, f.name.replace("_", " "))
            h = f"{h} (default: {default!r})".replace("%", "%%")
            k = argument_kind(hints.get(f.name), default)
            if k.kind == "bool":
                g.add_argument(flag(comp, f.name), dest=dest, default=None, help=h,
                               action=argparse.BooleanOptionalAction)
            else:
                g.add_argument(flag(comp, f.name), dest=dest, default=None, type=k.type,
                               nargs=k.nargs, choices=k.choices, help=h,
                               metavar=None if k.choices else k.type.__name__.upper())


def overrides_from_args(args) -> dict[str, dict[str, object]]:
    """``{component: {field: value}}`` for the generated options the user gave."""
    out: dict[str, dict[str, object]] = {}
    for k, v in vars(args).items():
        if k.startswith("opt__") and v is not None:
            _, comp, field = k.split("__", 2)
            out.setdefault(comp, {})[field] = tuple(v) if isinstance(v, list) else v
    return out

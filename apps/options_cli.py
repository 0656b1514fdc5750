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
import functools
import inspect
import re
import types
import typing


_ROLES = re.compile(r":(?:func|class|meth|data|attr|mod|obj):`~?([^`]+)`")


def plain(text: str) -> str:
    """Docstring text for a terminal: Sphinx roles and ``literal`` quotes removed, whitespace
    collapsed (``:func:`run_vo``` -> ``run_vo()``, ````[vo]```` -> ``[vo]``)."""
    text = _ROLES.sub(lambda m: m.group(1).rsplit(".", 1)[-1] + ("()" if m.group(0).startswith(":func")
                                                                   or m.group(0).startswith(":meth")
                                                                   else ""), text)
    return re.sub(r"\s+", " ", text.replace("``", "")).strip()


def _comment_help(src: str) -> dict[str, str]:
    """``field: T = default  #: help`` comments of a class's source."""
    return {m.group(1): m.group(2).strip()
            for m in re.finditer(r"^\s+(\w+)\s*:[^=\n]*=[^\n#]*#:\s*(.+)$", src, re.M)}


#: ````name````, or ````a````, ````b```` (and ````c````), followed by a colon: the start of a
#: field's description in an options docstring.
_DOC_ENTRY = re.compile(r"((?:``\w+``(?:,\s*|\s+and\s+|\s*/\s*)?)+):\s")


def _docstring_help(doc: str, fields: set[str]) -> dict[str, str]:
    """Field descriptions of an options docstring written ````field````: text (entries end at
    the next entry, at ``; ``/``. `` before it, or at the paragraph's end); the first sentence,
    in plain text."""
    out: dict[str, str] = {}
    for para in doc.split("\n\n"):
        para = " ".join(para.split())
        entries = [m for m in _DOC_ENTRY.finditer(para)      # ``t``: in a sentence is no entry
                   if set(re.findall(r"``(\w+)``", m.group(1))) & fields]
        for i, m in enumerate(entries):
            names = [n for n in re.findall(r"``(\w+)``", m.group(1)) if n in fields]
            if not names:
                continue
            end = entries[i + 1].start() if i + 1 < len(entries) else len(para)
            text = para[m.end():end].strip().rstrip(";").strip()
            # the first sentence (not cut inside parentheses or after 'e.g.'/numbers)
            depth, cut = 0, len(text)
            for j, ch in enumerate(text):
                depth += (ch == "(") - (ch == ")")
                if depth == 0 and ch == "." and (j + 1 == len(text) or text[j + 1] == " ") \
                        and not text[max(0, j - 3):j + 1].endswith(("e.g.", "i.e.", "vs.")):
                    cut = j
                    break
            text = plain(text[:cut]).rstrip(";,")
            for n in names:
                out.setdefault(n, text)
    return out


@functools.lru_cache(maxsize=None)
def _module_lines(path: str) -> tuple[str, ...]:
    try:
        with open(path, encoding="utf-8") as f:
            return tuple(f.read().splitlines())
    except (OSError, UnicodeDecodeError):
        return ()


def _class_source(cls) -> str:
    """The source of a top-level class: its ``class`` line to the next top-level statement of
    its module ("" where that cannot be read). Not ``inspect.getsource``, which parses the
    whole module with ``ast`` for a class: 0.15 s of every ``pcaflow vo`` run."""
    try:
        path = inspect.getsourcefile(cls)
    except TypeError:
        return ""
    lines = _module_lines(path) if path else ()
    head = re.compile(rf"class {re.escape(cls.__name__)}\b")
    for i, line in enumerate(lines):
        if head.match(line):
            j = i + 1
            while j < len(lines) and (not lines[j] or lines[j][0] in " \t#)"):
                j += 1
            return "\n".join(lines[i:j])
    return ""


def _field_help(cls) -> dict[str, str]:
    """Help of each field: its description in the class docstring and its ``#:`` comment
    (often the unit and the paper's value), joined."""
    src = _class_source(cls)
    fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    comments = _comment_help(src)
    docs = _docstring_help(inspect.getdoc(cls) or "", fields)
    out = {}
    for name in fields | set(comments):
        parts = [plain(p) for p in (docs.get(name), comments.get(name)) if p]
        if parts:
            out[name] = "; ".join(parts)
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
        doc = plain((inspect.getdoc(type(opts)) or "").split("\n\n")[0])
        extra = f" [{note[comp]}]" if note and comp in note else ""
        g = parser.add_argument_group(f"{comp} options", f"{doc}{extra}")
        helps = _field_help(type(opts))
        hints = _field_hints(type(opts))
        for f in dataclasses.fields(opts):
            default = getattr(opts, f.name)
            dest = f"opt__{comp}__{f.name}"
            k = argument_kind(hints.get(f.name), default)
            h = helps.get(f.name) or (f"run the {comp} stage" if f.name == "enabled" else
                                      f"{f.name.replace('_', ' ')}: see the [{comp}] table in "
                                      f"the documentation")
            shown = ("on" if default else "off") if k.kind == "bool" else (
                " ".join(map(str, default)) if isinstance(default, tuple) else default)
            h = f"{h} (default: {shown})".replace("%", "%%")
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

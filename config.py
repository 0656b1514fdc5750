"""One configuration of option dataclasses: print, save to and load from TOML.

A configuration is a mapping ``component name -> frozen options dataclass`` (for example
``{"pca": PcaFlowOptions(...), "refractory": RefractoryOptions(...)}``). In TOML each component
is a table of its fields::

    [pca]
    neighbourhood = 7

Only scalars (bool, int, float, str) and lists of them are supported, which is all the options
of pcaflow use. Loading never lets another exception out: a file that is missing, unreadable,
not UTF-8 or not TOML, and a value of the wrong type, are :class:`ConfigError` naming the file
and the position (byte, line and column, or ``[table] key``).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from typing import Any

from pcaflow.errors import ConfigError


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and v != v:
            return "nan"
        if isinstance(v, float) and v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        raise ConfigError("None cannot be written to TOML; give the option a value")
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def to_toml(config: dict[str, Any], header: str | None = None) -> str:
    """TOML text of a configuration (dataclasses, or plain dicts of scalars)."""
    lines = [f"# {line}" for line in (header or "").splitlines()]
    for name, opts in config.items():
        fields = dataclasses.asdict(opts) if dataclasses.is_dataclass(opts) else dict(opts)
        lines.append(f"\n[{name}]")
        for k, v in fields.items():
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines).lstrip("\n") + "\n"


#: Largest configuration file read, bytes (options files are a few kB).
MAX_TOML_BYTES = 1 << 20


def load_toml(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Read a TOML configuration file into ``{component: {field: value}}``."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the configuration file "
                          f"({exc.strerror or exc})") from exc
    if len(raw) > MAX_TOML_BYTES:
        raise ConfigError(f"{path}, byte {MAX_TOML_BYTES}: configuration file is larger than "
                          f"{MAX_TOML_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}, line {line} (byte {exc.start}): not UTF-8 text "
                          f"(TOML files are UTF-8)") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    except RecursionError as exc:  # absurdly nested arrays / inline tables
        raise ConfigError(f"{path}: not valid TOML (nested too deeply)") from exc
    for k, v in data.items():
        if not isinstance(v, dict):
            raise ConfigError(f"{path}, key {k!r}: top-level key {k!r} must be a [table] of "
                              f"options")
    return data


def _type_problem(current: Any, annotation: Any, value: Any) -> str | None:
    """What is wrong with ``value`` for a field whose default is ``current`` (None: fine)."""
    def kind(v):
        if isinstance(v, bool):
            return "a boolean"
        if isinstance(v, int):
            return "an integer"
        if isinstance(v, float):
            return "a number"
        if isinstance(v, str):
            return "a string"
        if isinstance(v, (list, tuple)):
            return "a list"
        return f"a {type(v).__name__}"

    if current is None:  # an optional field: any scalar its validate() accepts
        ann = str(annotation)
        for name, want in (("bool", bool), ("int", int), ("float", (int, float)), ("str", str)):
            if name in ann and isinstance(value, want) and not (want is int and isinstance(value, bool)):
                return None
        return None if isinstance(value, (bool, int, float, str)) else f"got {kind(value)}"
    if isinstance(current, bool):
        return None if isinstance(value, bool) else f"expected a boolean, got {kind(value)} {value!r}"
    if isinstance(current, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else f"expected an integer, got {kind(value)} {value!r}"
    if isinstance(current, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else f"expected a number, got {kind(value)} {value!r}"
    if isinstance(current, str):
        return None if isinstance(value, str) else f"expected a string, got {kind(value)} {value!r}"
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            return f"expected a list, got {kind(value)} {value!r}"
        if current:
            for x in value:
                problem = _type_problem(current[0], None, x)
                if problem is not None:
                    return f"list element: {problem}"
        elif any(isinstance(x, (list, tuple, dict)) for x in value):
            return "expected a list of scalars"
    return None


def apply_overrides(defaults: dict[str, Any], overrides: dict[str, dict[str, Any]],
                    source: str = "configuration") -> dict[str, Any]:
    """Replace fields of the option dataclasses in ``defaults``; unknown names are errors."""
    out = dict(defaults)
    for comp, fields in overrides.items():
        if comp not in out:
            raise ConfigError(f"{source}: unknown component [{comp}]; expected one of "
                              f"{', '.join(sorted(out))}")
        if not isinstance(fields, dict):
            raise ConfigError(f"{source}: [{comp}] must be a table of options")
        fields = dict(fields)
        cls_fields = {f.name: f for f in dataclasses.fields(out[comp])}
        for k, v in fields.items():
            if k not in cls_fields:
                raise ConfigError(f"{source}: [{comp}] has no option {k!r}; expected one of "
                                  f"{', '.join(sorted(cls_fields))}")
            cur = getattr(out[comp], k)
            problem = _type_problem(cur, cls_fields[k].type, v)
            if problem is not None:
                raise ConfigError(f"{source}, [{comp}] {k}: {problem}")
            if isinstance(cur, tuple) and isinstance(v, list):
                fields[k] = tuple(v)
            elif isinstance(cur, float) and isinstance(v, int) and not isinstance(v, bool):
                fields[k] = float(v)
        try:
            out[comp] = dataclasses.replace(out[comp], **fields)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: [{comp}]: {exc}") from None
        validate = getattr(out[comp], "validate", None)
        if callable(validate):
            try:
                validate()
            except ConfigError as exc:
                raise ConfigError(f"{source}, [{comp}]: {exc}") from exc
            except (TypeError, ValueError, OverflowError, ZeroDivisionError) as exc:
                raise ConfigError(f"{source}, [{comp}]: {type(exc).__name__}: {exc}") from exc
    return out

"""YAML reading that remembers line numbers, and typed field access that names file and line.

Mappings load as :class:`YamlMap` (a dict with ``line`` and ``key_lines``), sequences as
:class:`YamlSeq` (a list with ``line`` and ``item_lines``); lines are 1-based. OpenCV's
``!!opencv-matrix`` tag loads as a plain mapping (``rows``, ``cols``, ``dt``, ``data``).
Numbers may be written in any form Python's ``float`` accepts: YAML 1.1 reads ``1e-5`` (no dot)
as a string, which hand-written calibration files often contain.
"""

from __future__ import annotations

import math

import yaml

from pcaflow.errors import CalibrationError, relayed


class YamlMap(dict):
    """A mapping with its 1-based ``line`` and the ``key_lines`` of each key."""

    line: int = 0
    key_lines: dict


class YamlSeq(list):
    """A sequence with its 1-based ``line`` and the ``item_lines`` of each element."""

    line: int = 0
    item_lines: list


class _LineLoader(yaml.SafeLoader):
    pass


def _construct_map(loader, node):
    loader.flatten_mapping(node)
    out = YamlMap()
    out.line = node.start_mark.line + 1
    out.key_lines = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            out[key] = loader.construct_object(value_node, deep=True)
        except TypeError:  # unhashable key such as a list
            raise yaml.constructor.ConstructorError(
                None, None, "mapping key is not a scalar", key_node.start_mark
            ) from None
        out.key_lines[key] = key_node.start_mark.line + 1
    return out


def _construct_seq(loader, node):
    out = YamlSeq(loader.construct_object(child, deep=True) for child in node.value)
    out.line = node.start_mark.line + 1
    out.item_lines = [child.start_mark.line + 1 for child in node.value]
    return out


_LineLoader.add_constructor("tag:yaml.org,2002:map", _construct_map)
_LineLoader.add_constructor("tag:yaml.org,2002:seq", _construct_seq)
_LineLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_map)


def load_yaml(path, text: str):
    """Parse one YAML document; syntax errors become CalibrationError at their line and column."""
    try:
        return yaml.load(text, Loader=_LineLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        position = None if mark is None else f"line {mark.line + 1}, column {mark.column + 1}"
        raise CalibrationError(path, f"invalid YAML: {exc.problem or exc.context}", position=position) from None
    except yaml.reader.ReaderError as exc:  # a control character or bad encoding: no mark
        line = text[:exc.position].count("\n") + 1
        raise CalibrationError(path, f"invalid YAML: {exc.reason} {exc.character!r}",
                               position=f"line {line} (character {exc.position})") from None
    except yaml.YAMLError as exc:
        raise CalibrationError(path, f"invalid YAML: {exc}", position="line 1 (document)") from None
    except (ValueError, TypeError, OverflowError, RecursionError, KeyError) as exc:
        # PyYAML's constructors raise these for a bad !!timestamp / !!binary / merge key, and a
        # deeply nested document exhausts the recursion limit
        raise CalibrationError(path, f"invalid YAML value ({relayed(exc)})",
                               position="line 1 (document)") from exc


def line_of(container, key=None) -> str | None:
    """``"line N"`` of ``container[key]`` (or of the container itself), when known."""
    if isinstance(container, YamlMap) and key is not None and key in container.key_lines:
        return f"line {container.key_lines[key]}"
    if isinstance(container, YamlSeq) and isinstance(key, int) and 0 <= key < len(container.item_lines):
        return f"line {container.item_lines[key]}"
    line = getattr(container, "line", 0)
    return f"line {line}" if line else None


def require_map(path, value, what: str, position: str | None) -> YamlMap:
    if not isinstance(value, dict):
        raise CalibrationError(path, f"{what} must be a mapping, got {type(value).__name__}", position=position)
    return value


def get(path, mapping: YamlMap, key: str, what: str):
    """``mapping[key]`` or a CalibrationError 'missing key' at the mapping's line."""
    if key not in mapping:
        raise CalibrationError(path, f"missing key '{what}'", position=line_of(mapping))
    return mapping[key]


def as_number(path, value, what: str, position: str | None) -> float:
    """A finite float from a YAML scalar (numbers, or strings such as '1e-5'); never a bool."""
    if isinstance(value, bool) or value is None or isinstance(value, (dict, list)):
        raise CalibrationError(path, f"{what} must be a number, got {value!r}", position=position)
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(path, f"{what} must be a number, got {value!r}", position=position) from None
    if not math.isfinite(out):
        raise CalibrationError(path, f"{what} must be finite, got {value!r}", position=position)
    return out


def as_int(path, value, what: str, position: str | None, minimum: int = 1) -> int:
    """An integer >= ``minimum`` (default: positive) from a YAML scalar."""
    out = as_number(path, value, what, position)
    if not out.is_integer() or out < minimum:
        kind = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise CalibrationError(path, f"{what} must be {kind}, got {value!r}", position=position)
    return int(out)


def as_numbers(path, value, what: str, counts: tuple[int, ...], position: str | None) -> list[float]:
    """A list of numbers with one of the allowed ``counts`` (each element checked at its own line)."""
    if not isinstance(value, list):
        raise CalibrationError(path, f"{what} must be a list of numbers, got {value!r}", position=position)
    if len(value) not in counts:
        expected = " or ".join(str(c) for c in counts)
        raise CalibrationError(path, f"{what} must have {expected} values, got {len(value)}", position=position)
    return [as_number(path, v, f"{what}[{i}]", line_of(value, i) or position) for i, v in enumerate(value)]

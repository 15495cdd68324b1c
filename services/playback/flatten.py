"""Messages of one key as columns: every numeric field a float64 array, every other field a list.

Field paths are ``pose_tool_base.position_m[0]``-style. Most keys have one shape (the same fields and
list lengths in every message), so a small accessor function is compiled per shape and applied to each
decoded message: one tuple per message instead of a walk over its tree. A message of another shape
(an optional field set, a longer list) gets its own accessor; a path a message lacks reads NaN (numeric)
or ``MISSING`` (other).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np

MISSING = ("<missing>",)
"""Placeholder of a non-numeric field a message does not have."""


class _ShapeMismatch(Exception):
    pass


@dataclass
class Shape:
    numeric_paths: list[str]
    exact_paths: list[str]
    extract: object  # (message) -> (numeric tuple, exact tuple)


def _walk(obj, path: str, expr: str, shape: tuple[list, list, list, list, list]) -> None:
    num_paths, num_exprs, ex_paths, ex_exprs, guards = shape
    if isinstance(obj, dict):
        guards.append(f"len({expr})=={len(obj)}")
        for key, value in obj.items():
            _walk(value, f"{path}.{key}" if path else str(key), f"{expr}[{key!r}]", shape)
    elif isinstance(obj, list):
        guards.append(f"len({expr})=={len(obj)}")
        if not obj:
            ex_paths.append(path)
            ex_exprs.append("()")
        for i, value in enumerate(obj):
            _walk(value, f"{path}[{i}]", f"{expr}[{i}]", shape)
    elif isinstance(obj, bool) or obj is None or isinstance(obj, str):
        ex_paths.append(path or "$")
        ex_exprs.append(expr)
    elif isinstance(obj, int | float):
        num_paths.append(path or "$")
        num_exprs.append(expr)
    else:  # pragma: no cover - JSON decodes to nothing else
        ex_paths.append(path or "$")
        ex_exprs.append(f"repr({expr})")


_shape_cache: dict[str, Shape] = {}


def shape_of(message) -> Shape:
    parts: tuple[list, list, list, list, list] = ([], [], [], [], [])
    _walk(message, "", "m", parts)
    num_paths, num_exprs, ex_paths, ex_exprs, guards = parts
    guard = " and ".join(guards) or "True"
    source = (f"def extract(m):\n    if not ({guard}):\n        raise _ShapeMismatch\n"
              f"    return ({''.join(e + ',' for e in num_exprs)}), ({''.join(e + ',' for e in ex_exprs)})\n")
    shape = _shape_cache.get(source)
    if shape is None:
        namespace: dict = {"_ShapeMismatch": _ShapeMismatch}
        exec(compile(source, "<flatten>", "exec"), namespace)  # noqa: S102 - code built from field names above
        shape = _shape_cache[source] = Shape(num_paths, ex_paths, namespace["extract"])
    return shape


@dataclass
class Columns:
    """The fields of a list of messages: one entry per message, NaN / ``MISSING`` where one lacks the field."""

    n: int
    numeric: dict[str, np.ndarray] = field(default_factory=dict)
    exact: dict[str, np.ndarray] = field(default_factory=dict)
    undecodable: list[int] = field(default_factory=list)
    """Indices of payloads that are not a JSON object (all their fields read as missing)."""


_decoder = msgspec.json.Decoder()


def read_seq_source(payload: bytes) -> tuple[int, str] | None:
    """``seq`` and ``source`` of a message header, reading as little as possible.

    The stack's encoder writes the header first (``{"seq":N,"stamp_ns":N,"source":"..."``), so those bytes are
    read directly; any other layout goes through a full header decode. None: not a message."""
    if payload.startswith(b'{"seq":'):
        comma = payload.find(b",", 7)
        if comma > 7 and payload.startswith(b'"stamp_ns":', comma + 1):
            comma2 = payload.find(b",", comma + 12)
            if comma2 > 0 and payload.startswith(b'"source":"', comma2 + 1):
                end = payload.find(b'"', comma2 + 11)
                source = payload[comma2 + 11:end]
                if end > 0 and b"\\" not in source:
                    try:
                        return int(payload[7:comma]), source.decode()
                    except (ValueError, UnicodeDecodeError):
                        pass
    from services.recorder.stats import read_header

    header = read_header(payload)
    return None if header is None else (header.seq, header.source)


def _object_array(values: list) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out


def flatten(payloads: list[bytes]) -> Columns:
    """Decode and flatten ``payloads`` (JSON objects) into columns; see the module docstring."""
    n = len(payloads)
    groups: dict[int, tuple[Shape, list[int], list[tuple], list[tuple]]] = {}
    undecodable: list[int] = []
    current: Shape | None = None
    decode = _decoder.decode
    for row, payload in enumerate(payloads):
        try:
            message = decode(payload)
        except msgspec.DecodeError:
            undecodable.append(row)
            continue
        if not isinstance(message, dict):
            undecodable.append(row)
            continue
        try:
            if current is None:
                raise _ShapeMismatch
            nums, exs = current.extract(message)
        except (_ShapeMismatch, KeyError, IndexError, TypeError):
            current = shape_of(message)
            nums, exs = current.extract(message)
        group = groups.get(id(current))
        if group is None:
            group = groups[id(current)] = (current, [], [], [])
        group[1].append(row)
        group[2].append(nums)
        group[3].append(exs)
    numeric: dict[str, np.ndarray] = {}
    exact_lists: dict[str, list] = {}
    for shape, rows, nums, exs in groups.values():
        index = np.asarray(rows, dtype=np.int64)
        if shape.numeric_paths:
            try:
                matrix = np.asarray(nums, dtype=np.float64)
            except (TypeError, ValueError):  # a mistyped value: column by column below
                matrix = None
            for j, path in enumerate(shape.numeric_paths):
                column = numeric.get(path)
                if column is None:
                    column = numeric[path] = np.full(n, np.nan)
                column[index] = matrix[:, j] if matrix is not None else [_as_float(r[j]) for r in nums]
        for j, path in enumerate(shape.exact_paths):
            column = exact_lists.get(path)
            if column is None:
                column = exact_lists[path] = [MISSING] * n
            for row, values_row in zip(rows, exs, strict=True):
                column[row] = values_row[j]
    return Columns(n=n, numeric=numeric, exact={p: _object_array(v) for p, v in exact_lists.items()},
                   undecodable=undecodable)


def _as_float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")

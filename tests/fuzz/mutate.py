"""Mutations for the fuzz suite: byte edits for binary logs, structured edits for JSON, TOML, .npz."""

from __future__ import annotations

import io
import json
import math
import struct
from typing import Any

import numpy as np
from hypothesis import strategies as st

# --- bytes ---------------------------------------------------------------------------------------

_INTS = [
    0,
    1,
    0x7F,
    0x80,
    0xFF,
    0x7FFF,
    0x8000,
    0xFFFF,
    0x7FFFFFFF,
    0x80000000,
    0xFFFFFFFF,
    2**63 - 1,
    2**64 - 1,
]

EDIT = st.tuples(
    st.sampled_from(["flip", "set", "insert", "delete", "truncate", "dup", "int"]),
    st.floats(0.0, 1.0),
    st.binary(min_size=1, max_size=24),
    st.integers(0, 63),
)
EDITS = st.lists(EDIT, min_size=1, max_size=4)


def apply_edits(raw: bytes, edits: list[tuple[str, float, bytes, int]]) -> bytes:
    """Apply byte edits at relative positions (so one strategy fits files of any size)."""
    b = bytearray(raw)
    for op, where, data, k in edits:
        if not b:
            break
        i = min(int(where * len(b)), len(b) - 1)
        if op == "flip":
            b[i] ^= 1 << (k % 8)
        elif op == "set":
            b[i : i + len(data)] = data
        elif op == "insert":
            b[i:i] = data
        elif op == "delete":
            del b[i : i + 1 + k * 8]
        elif op == "truncate":
            del b[i:]
        elif op == "dup":
            b[i:i] = b[i : i + 1 + k * 16]
        else:  # an interesting integer over 1, 2, 4 or 8 bytes, either byte order
            width = (1, 2, 4, 8)[k % 4]
            v = _INTS[k % len(_INTS)] & ((1 << (8 * width)) - 1)
            b[i : i + width] = v.to_bytes(width, "little" if k % 2 else "big")
    return bytes(b)


# --- JSON-like trees -----------------------------------------------------------------------------

INTERESTING: list[Any] = [
    0, -1, 1, 2, 3, 7, 2**31, 10**6, 10**9, 10**18, -(10**9), 1e308, -1e308, 1e-308, 0.5,
    math.nan, math.inf, -math.inf, "", "x" * 300, "I32", "F64", "U8", "BOGUS", "../../etc/passwd",
    [], {}, None, True, False, [1, 2, 3], [0, 10**12], [10**6, 10**6, 10**6], {"bogus": 1},
]  # fmt: skip

TREE_EDIT = st.tuples(
    st.sampled_from(["replace", "replace", "replace", "delete", "add", "rename"]),
    st.integers(0, 10**6),
    st.sampled_from(range(len(INTERESTING))),
)
TREE_EDITS = st.lists(TREE_EDIT, min_size=1, max_size=3)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _get(obj: Any, path: tuple) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def apply_tree_edits(obj: Any, edits: list[tuple[str, int, int]]) -> Any:
    """Replace, delete, add or rename nodes of a JSON-like tree (a deep copy is edited)."""
    obj = json.loads(json.dumps(obj))
    for op, which, val in edits:
        paths = [p for p in _paths(obj) if p]
        if not paths:
            break
        path = paths[which % len(paths)]
        parent = _get(obj, path[:-1])
        key = path[-1]
        value = json.loads(json.dumps(INTERESTING[val], allow_nan=True))
        if op == "replace":
            parent[key] = value
        elif op == "delete":
            del parent[key]
        elif op == "add" and isinstance(parent, dict):
            parent[f"bogus_{which % 7}"] = value
        elif op == "add" and isinstance(parent, list):
            parent.append(value)
        elif op == "rename" and isinstance(parent, dict):
            parent[f"{key}_x"] = parent.pop(key)
    return obj


def deep_json(depth: int) -> str:
    return "[" * depth + "]" * depth


# --- TOML ----------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None and not isinstance(x, dict)) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    return '"null"'


def to_toml(tables: dict[str, Any]) -> str:
    """A small TOML writer: top-level tables of scalars, lists and inline tables."""
    lines = []
    for name, body in tables.items():
        if not isinstance(body, dict):
            lines.append(f"{name} = {_toml_value(body)}")
            continue
        lines.append(f"[{name}]")
        for k, v in body.items():
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


# --- safetensors ---------------------------------------------------------------------------------


def split_safetensors(raw: bytes) -> tuple[dict, bytes]:
    n = struct.unpack("<Q", raw[:8])[0]
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def join_safetensors(header: Any, data: bytes, *, length_delta: int = 0) -> bytes:
    h = json.dumps(header, allow_nan=True).encode()
    return struct.pack("<Q", max(0, len(h) + length_delta)) + h + data


# --- .npz ----------------------------------------------------------------------------------------

NPZ_VALUES: list[Any] = [
    np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4, 4), np.float32), np.zeros((4, 4), bool),
    np.zeros((0, 4, 4), bool), np.ones((1, 1, 1), bool), np.zeros((4, 4, 4, 2), bool),
    np.array(math.nan), np.array(math.inf), np.array(1e308), np.array(-4.0), np.array(0.0),
    np.array([47.0, 8.0]), np.array([math.nan, 8.0, 400.0]), np.array([91.0, 8.0, 400.0]),
    np.array([47.0, 8.0, 1e308]), np.array("text"), np.array([b"x"]),
    np.array([{"a": 1}], dtype=object), np.zeros((3,), np.complex64),
]  # fmt: skip


def npz_bytes(members: dict[str, np.ndarray]) -> bytes:
    b = io.BytesIO()
    np.savez_compressed(b, **members)  # object arrays are pickled: the reader must refuse them
    return b.getvalue()

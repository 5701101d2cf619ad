"""One config convention for lfscan: dataclasses with ranges beside their fields, loaded strictly.

Every config dataclass is written the same way:

    @dataclass
    class EnvConfig:
        TABLE: ClassVar[str] = "env"              # the TOML table errors are named after

        window_vox: int = setting(11, ge=3, le=31)
        \"\"\"Edge of the observation window, voxels (odd).\"\"\"

        def __post_init__(self) -> None:
            check(self)                            # types, NaN/inf, the ranges above
            if self.window_vox % 2 == 0:           # rules that involve more than one field
                raise invalid(self, "window_vox", f"must be odd, got {self.window_vox}")

and is built from a TOML table with `from_dict(EnvConfig, table, where="env")`, which refuses
unknown keys (naming the table and the key) and coerces TOML's types. `check` refuses a value of
the wrong type, every NaN and infinity, and a number outside its field's range, with one line that
names the key and the allowed range: `env.r_scan must be a finite number in [0, 1e+06], got nan`.
The error is a `ConfigFieldError`, a ConfigError (so the CLI prints it as one line) that is also a
ValueError (so code written against `__post_init__`'s old ValueErrors keeps working).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from lfscan_cli.errors import ConfigError

T = TypeVar("T")

_RANGE = "lfscan_range"


class ConfigFieldError(ConfigError, ValueError):
    """One config field is wrong: names the key (with its table) and what it should be."""

    def __init__(self, table: str, key: str, problem: str) -> None:
        self.table, self.key, self.problem = table, key, problem
        super().__init__(f"{table}.{key} {problem}" if table else f"{key} {problem}")

    def under(self, table: str) -> ConfigFieldError:
        """The same error named after the table it was read from (e.g. `policy.env_config`)."""
        return ConfigFieldError(table, self.key, self.problem)


@dataclass(frozen=True)
class Range:
    """Closed or open bounds of a number (None = unbounded on that side)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, value: float) -> bool:
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return not (self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi))

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {_num(self.hi)}"
        return "any finite number"


def setting(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field with its allowed range (for a tuple/list field: the range of each item)."""
    if ge is not None and gt is not None or le is not None and lt is not None:
        raise TypeError("give ge or gt, le or lt, not both")
    rng = Range(
        lo=gt if gt is not None else ge,
        hi=lt if lt is not None else le,
        lo_open=gt is not None,
        hi_open=lt is not None,
    )
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={_RANGE: rng})
    return dataclasses.field(default=default, metadata={_RANGE: rng})


def field_range(cls: type, name: str) -> Range | None:
    """The range declared for field `name` of dataclass `cls` (None if it has none)."""
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name == name:
            return f.metadata.get(_RANGE)
    raise KeyError(name)


def unranged_numbers(cls: type) -> list[str]:
    """Numeric fields of `cls` (numbers, or tuples/lists of numbers) that declare no range."""
    hints = typing.get_type_hints(cls)
    return [
        f.name
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if _numeric(hints.get(f.name, Any)) and _RANGE not in f.metadata
    ]


def table_name(obj_or_cls: Any) -> str:
    """The TOML table a config class is read from (its TABLE, else the class name)."""
    cls = obj_or_cls if isinstance(obj_or_cls, type) else type(obj_or_cls)
    return str(getattr(cls, "TABLE", cls.__name__))


def invalid(obj: Any, key: str, problem: str) -> ConfigFieldError:
    """The error to raise for field `key` of config `obj` (`problem` reads "must be ..., got ...")."""
    return ConfigFieldError(table_name(obj), key, problem)


def check(obj: Any) -> None:
    """Check every field of config dataclass `obj`: type, finiteness and declared range.

    Call it first in `__post_init__`. Integers given for float fields become floats, lists given
    for tuple fields become tuples (in place), so what is stored is what was checked. Nested config
    dataclasses check themselves when they are built; a dict given for one is built here.
    """
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        tp = hints.get(f.name, Any)
        value = getattr(obj, f.name)
        if isinstance(value, dict) and _dataclass_type(tp) is not None:
            value = from_dict(_dataclass_type(tp), value, where=f"{table_name(obj)}.{f.name}")
        else:
            value = _checked(tp, value, f.metadata.get(_RANGE), lambda p, k=f.name: invalid(obj, k, p))
        object.__setattr__(obj, f.name, value)


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict; a missing or malformed file is a ConfigError."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {p} is not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"config file {p} nests its tables or arrays too deeply") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {p} is not UTF-8 text (is it a TOML file?)") from None
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e.strerror}") from None


def from_dict(cls: type[T], data: dict[str, Any] | None, *, where: str = "") -> T:
    """Build dataclass `cls` from `data`, checking key names and coercing simple types.

    Nested dataclass fields take nested tables. Unknown keys are a ConfigError naming the key; a
    bad value is a ConfigFieldError named `where.key` (where defaults to the class's table).
    """
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"[{where or table_name(cls)}] must be a table")
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    label = where or table_name(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        shown = ", ".join(str(k)[:40] for k in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise ConfigError(f"unknown key(s) in [{label}]: {shown} (known: {', '.join(fields)})")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(
            hints.get(name, Any), value, f"{label}.{name}", fields[name].metadata.get(_RANGE)
        )
    try:
        return cls(**kwargs)
    except ConfigFieldError as e:
        if e.table != table_name(cls):  # a nested table's error already names its table
            raise
        raise e.under(label) from None
    except ConfigError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise ConfigError(f"invalid [{label}]: {e}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a plain dict (tuples become lists), for TOML/JSON storage."""
    return _plain(dataclasses.asdict(obj))


def replace(obj: T, overrides: dict[str, Any], *, where: str = "") -> T:
    """A copy of dataclass `obj` with `overrides` (None values are ignored) applied and type-checked."""
    merged = to_dict(obj)
    for k, v in overrides.items():
        if v is not None:
            merged[k] = v
    return from_dict(type(obj), merged, where=where)


# --- internals ---------------------------------------------------------------------------------------


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _dataclass_type(tp: Any) -> type | None:
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return tp
    return None


def _numeric(tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp in (int, float):
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_numeric(a) for a in typing.get_args(tp) if a is not type(None))
    if origin in (tuple, list) or _is_sequence(origin):
        return any(_numeric(a) for a in typing.get_args(tp) if a is not Ellipsis)
    return False


def _is_sequence(origin: Any) -> bool:
    import collections.abc

    return origin is collections.abc.Sequence


def _checked(tp: Any, value: Any, rng: Range | None, err: Any) -> Any:
    """`value` as type `tp` within `rng`, or raise err(problem)."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if _dataclass_type(tp) is not None:
        if not isinstance(value, tp):
            raise err(f"must be a table ({tp.__name__}), got {_show(value)}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        last = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _checked(a, value, rng, err)
            except ConfigFieldError as e:
                last = e
        raise last or err(f"has an invalid value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise err(f"must be one of {', '.join(map(repr, allowed))}, got {_show(value)}")
        return value
    if origin in (tuple, list) or _is_sequence(origin):
        if not isinstance(value, list | tuple):
            raise err(f"must be a list, got {_show(value)}")
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        if origin is tuple and args and typing.get_args(tp)[-1] is not Ellipsis:
            if len(args) != len(value):
                raise err(f"must have {len(args)} items, got {len(value)}")
            items = [_checked(a, v, rng, err) for a, v in zip(args, value, strict=True)]
        else:
            inner = args[0] if args else Any
            items = [_checked(inner, v, rng, err) for v in value]
        return list(items) if origin is list else tuple(items)
    if tp is bool:
        if not isinstance(value, bool | _np_bool()):
            raise err(f"must be true or false, got {_show(value)}")
        return bool(value)
    if tp is int:
        if isinstance(value, bool) or not _is_int(value):
            raise err(f"must be an integer{_in(rng)}, got {_show(value)}")
        value = int(value)
        if rng is not None and value not in rng:
            raise err(f"must be an integer in {rng}, got {value}")
        return value
    if tp is float:
        if isinstance(value, bool) or not _is_real(value):
            raise err(f"must be a number{_in(rng)}, got {_show(value)}")
        value = float(value)
        if not math.isfinite(value) or (rng is not None and value not in rng):
            raise err(f"must be a finite number{_in(rng)}, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise err(f"must be a string, got {_show(value)}")
        return value
    return value


def _in(rng: Range | None) -> str:
    return f" in {rng}" if rng is not None and (rng.lo is not None or rng.hi is not None) else ""


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _np_bool() -> type:
    import numpy as np

    return np.bool_


def _is_int(value: Any) -> bool:
    import numpy as np

    return isinstance(value, int | np.integer)


def _is_real(value: Any) -> bool:
    import numpy as np

    return isinstance(value, int | float | np.integer | np.floating)


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def _coerce(tp: Any, value: Any, where: str, rng: Range | None = None) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table")
        return from_dict(tp, value, where=where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        last: ConfigError | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where, rng)
            except ConfigError as e:
                last = e
        raise last or ConfigError(f"{where}: invalid value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where} must be one of {', '.join(map(repr, allowed))}, got {_show(value)}")
        return value
    if origin in (tuple, list) or _is_sequence(origin):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {_show(value)}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where} must have {len(args)} items, got {len(value)}")
            return tuple(_coerce(a, v, where, rng) for a, v in zip(args, value, strict=True))
        inner = args[0] if args else Any
        out = [_coerce(inner, v, where, rng) for v in value]
        return out if origin is list else tuple(out)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where} must be true or false, got {_show(value)}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            # 3.0 from a JSON writer is 3; 1e308 passes here and fails its field's range.
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where} must be an integer{_in(rng)}, got {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number{_in(rng)}, got {_show(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {_show(value)}")
        return value
    return value

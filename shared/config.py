"""Validated configuration: one TOML file per service, plus command-line overrides.

A service's configuration is a tree of frozen dataclasses whose fields are
declared with :func:`setting` (default, one-line doc, bounds). :func:`load`
reads a TOML file, applies ``--set section.key=value`` overrides, and builds
the tree, checking every value. Every problem is reported at once, and each
names its field and what is allowed::

    ConfigError: robot.toml has 2 problems:
      - zenoh.mode: 'pear' is not one of 'client', 'peer'
      - watchdog.deadline_ms: 0 is below the minimum 1

Unknown keys are errors too (with a "did you mean" hint), so a typo never
silently falls back to a default. ``tripilot config --reference`` prints every
field of every service from the same declarations (docs/config.md).
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from .errors import ConfigError

T = TypeVar("T")


def setting(
    default: Any,
    doc: str,
    *,
    min: float | None = None,
    max: float | None = None,
    unit: str = "",
) -> Any:
    """Declare a config field: its default, a one-line doc, optional bounds and unit."""
    meta = {"doc": doc, "min": min, "max": max, "unit": unit}
    if isinstance(default, (list, dict)) or dataclasses.is_dataclass(default):
        value = default
        return dataclasses.field(default_factory=lambda: value, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type[T], doc: str, factory: Callable[[], T] | None = None) -> Any:
    """Declare a nested section with its own defaults (or those ``factory`` builds)."""
    return dataclasses.field(
        default_factory=factory or cls, metadata={"doc": doc, "min": None, "max": None, "unit": ""}
    )


# --------------------------------------------------------------------------- building


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return f"list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    if tp is type(None):
        return "none"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


class _Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, path: str, text: str) -> None:
        self.items.append(f"{path or '<root>'}: {text}")


def _convert(tp: Any, value: Any, path: str, meta: Mapping[str, Any], problems: _Problems) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            problems.add(path, f"expected a table, got {value!r}")
            return None
        return _build(tp, value, path, problems)  # type: ignore[arg-type]
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            problems.add(path, f"{value!r} is not one of {', '.join(repr(a) for a in allowed)}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            trial = _Problems()
            out = _convert(arg, value, path, meta, trial)
            if not trial.items:
                return out
        problems.add(path, f"expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis and isinstance(value, (str, int, float)):
            value = (value,)  # `--set zenoh.connect=tcp/10.0.0.2:7447`: one value for a list of them
        if not isinstance(value, Sequence) or isinstance(value, str):
            problems.add(path, f"expected {_type_name(tp)}, got {value!r}")
            return value
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]", meta, problems) for i, v in enumerate(value))
        if len(value) != len(args):
            problems.add(path, f"expected {len(args)} values, got {len(value)}")
            return tuple(value)
        return tuple(
            _convert(a, v, f"{path}[{i}]", meta, problems) for i, (a, v) in enumerate(zip(args, value, strict=False))
        )
    if tp is bool:
        if not isinstance(value, bool):
            problems.add(path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            problems.add(path, f"expected an integer, got {value!r}")
            return value
        _check_bounds(value, path, meta, problems)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.add(path, f"expected a number, got {value!r}")
            return value
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            problems.add(path, "must be a finite number")
        _check_bounds(value, path, meta, problems)
        return value
    if tp is str:
        if not isinstance(value, str):
            problems.add(path, f"expected a string, got {value!r}")
        return value
    problems.add(path, f"unsupported config type {tp!r}")
    return value


def _check_bounds(value: float, path: str, meta: Mapping[str, Any], problems: _Problems) -> None:
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        problems.add(path, f"{value} is below the minimum {lo}")
    if hi is not None and value > hi:
        problems.add(path, f"{value} is above the maximum {hi}")


def _build(cls: type[T], data: Mapping[str, Any], prefix: str, problems: _Problems, base: Any = None) -> T:
    """Build ``cls`` from ``data``; fields missing from ``data`` come from ``base`` (or the defaults)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; known: {', '.join(fields)}"
            problems.add(f"{prefix}{key}", f"unknown field{hint}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        path = f"{prefix}{name}"
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            child_base = getattr(base, name) if base is not None else None
            if child_base is None and f.default_factory is not dataclasses.MISSING:
                child_base = f.default_factory()
            child = data.get(name, {})
            if not isinstance(child, Mapping):
                problems.add(path, f"expected a table, got {child!r}")
                continue
            kwargs[name] = _build(tp, child, f"{path}.", problems, child_base)  # type: ignore[arg-type]
        elif name in data:
            kwargs[name] = _convert(tp, data[name], path, f.metadata, problems)
        elif base is not None:
            kwargs[name] = getattr(base, name)
    if problems.items:
        # Still construct with defaults for reporting; the caller raises.
        kwargs = {k: v for k, v in kwargs.items() if not dataclasses.is_dataclass(hints[k]) or v is not None}
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        problems.add(prefix.rstrip("."), str(exc))
        return None  # type: ignore[return-value]
    check = getattr(obj, "validate", None)
    if callable(check) and not problems.items:
        try:
            check()
        except (ValueError, ConfigError) as exc:
            field = getattr(exc, "field", None)  # ConfigError(..., field="scene") names the field itself
            problems.add(f"{prefix}{field}" if field else prefix.rstrip("."), str(exc))
    return obj


def _set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{dotted}: {part} is not a table")
        node = nxt
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``section.key=value``; the value is read as TOML (bare words become strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def load(
    cls: type[T],
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    label: str | None = None,
    table: str | None = None,
) -> T:
    """Build a validated config from a TOML file (or defaults) and dotted-key overrides.

    ``table`` reads one table of the file instead of the whole (a deployment profile holds several).
    """
    data: dict[str, Any] = {}
    name = label or (str(path) if path else cls.__name__)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        if table is not None:
            part = data.get(table)
            if not isinstance(part, dict):
                raise ConfigError(f"{p} has no [{table}] table")
            data = part
    for key, value in (overrides or {}).items():
        _set_path(data, key, value)
    problems = _Problems()
    obj = _build(cls, data, "", problems)
    if problems.items:
        count = len(problems.items)
        raise ConfigError(
            f"{name} has {count} problem{'s' if count > 1 else ''}:\n" + "\n".join(f"  - {p}" for p in problems.items)
        )
    return obj


def to_dict(obj: Any) -> Any:
    """A config tree as plain TOML-able data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj


def reference_markdown(cls: type[Any], title: str) -> str:
    """Every field of a config tree: key, type, default, bounds and doc."""
    lines = [f"### {title}", "", "| Key | Type | Default | Meaning |", "|---|---|---|---|"]

    def walk(c: type[Any], prefix: str) -> None:
        hints = typing.get_type_hints(c)
        for f in dataclasses.fields(c):
            tp = hints[f.name]
            doc = f.metadata.get("doc", "")
            if dataclasses.is_dataclass(tp):
                walk(tp, f"{prefix}{f.name}.")  # type: ignore[arg-type]
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
            bounds = []
            if f.metadata.get("min") is not None:
                bounds.append(f"≥ {f.metadata['min']}")
            if f.metadata.get("max") is not None:
                bounds.append(f"≤ {f.metadata['max']}")
            unit = f.metadata.get("unit") or ""
            extra = " ".join(x for x in (unit and f"[{unit}]", ", ".join(bounds)) if x)
            meaning = f"{doc} {extra}".strip()
            lines.append(f"| `{prefix}{f.name}` | {_type_name(tp)} | `{_fmt_default(default)}` | {meaning} |")

    walk(cls, "")
    return "\n".join(lines)


def _fmt_default(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_fmt_default(v) for v in value) + "]"
    if value is None:
        return "unset"
    return str(value)

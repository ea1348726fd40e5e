"""Typed settings: frozen (nested) dataclasses set from `key=value` text and from JSON records.

A settings class is a frozen dataclass whose fields are values (bool, int, float, str, Path,
an enum, or tuples of them; records also `X | None`) or nested settings dataclasses
("sections"). A key names a value by
its dotted path (`train.lr_max`) or, where that name is unique among all values, by the bare
field name (`lr_max`). JSON records are `pipeline.io.to_jsonable(obj)`; reading one back is
strict: every key must be known and every field present, so a misspelt or stale key is an
error rather than a silent default (older records go through their owner's migration first).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import types
import typing
from collections.abc import Collection, Iterable
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import FdInputError

T = TypeVar("T")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """Field name → type of `cls` (evaluated once per class: a stage resolves hundreds of keys;
    callers only read the dict)."""
    return typing.get_type_hints(cls)


def _is_settings(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _is_enum(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, enum.Enum)


def value_paths(cls: type, fixed: Collection[str] = ()) -> dict[str, Any]:
    """Dotted path → type of every value field of settings class `cls`, in field order
    (sections recursed). `fixed`: top-level fields left out (not settable by key)."""
    out: dict[str, Any] = {}
    for name, tp in _hints(cls).items():
        if name in fixed:
            continue
        if _is_settings(tp):
            out.update({f"{name}.{k}": t for k, t in value_paths(tp).items()})
        else:
            out[name] = tp
    return out


def resolve_key(cls: type, key: str, fixed: Collection[str] = ()) -> str:
    """The dotted path `key` names in `cls` (see the module doc). Raises FdInputError for an
    unknown or ambiguous key."""
    paths = value_paths(cls, fixed)
    if "." in key:
        if key not in paths:
            raise FdInputError(f"--set: unknown config key {key!r}")
        return key
    owners = [p for p in paths if p.rsplit(".", 1)[-1] == key]
    if len(owners) == 1:
        return owners[0]
    if not owners:
        raise FdInputError(f"--set: unknown or ambiguous config key {key!r}; "
                           f"known: {', '.join(paths)}")
    sections = ", ".join(p.rsplit(".", 1)[0] if "." in p else "(top level)" for p in owners)
    raise FdInputError(f"--set: key {key!r} is ambiguous ({sections}); use section.{key}")


def parse_value(text: str, tp: Any, key: str) -> Any:
    """`text` as a value of type `tp` (bool: 1/true/yes/on, 0/false/no/off; tuples:
    comma-separated, optionally in brackets). Raises FdInputError naming `key`."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        parts = [p.strip() for p in text.strip("()[] ").split(",") if p.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse_value(p, args[0], key) for p in parts)
        if len(parts) != len(args):
            raise FdInputError(f"--set {key}: expected {len(args)} comma-separated values")
        return tuple(parse_value(p, a, key) for p, a in zip(parts, args))
    if origin in (typing.Union, types.UnionType):
        raise FdInputError(f"--set {key}: unsupported field type")
    try:
        if tp is bool:
            low = text.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if _is_enum(tp):
            return tp(text)
        if tp in (int, float, str, Path):
            return tp(text)
    except ValueError:
        choices = " (choices: " + ", ".join(e.value for e in tp) + ")" if _is_enum(tp) else ""
        raise FdInputError(f"--set {key}: cannot parse {text!r} as "
                           f"{getattr(tp, '__name__', tp)}{choices}") from None
    raise FdInputError(f"--set {key}: unsupported field type {tp}")


def split_override(item: str) -> tuple[str, str]:
    """`key=value` → (key, value), both stripped."""
    if "=" not in item:
        raise FdInputError(f"--set expects key=value, got {item!r}")
    key, value = (s.strip() for s in item.split("=", 1))
    return key, value


def replace_path(obj: T, path: str, value: Any) -> T:
    """A copy of settings `obj` with the value at dotted `path` replaced."""
    head, _, rest = path.partition(".")
    if not rest:
        return replace(obj, **{head: value})
    return replace(obj, **{head: replace_path(getattr(obj, head), rest, value)})


def apply_overrides(obj: T, overrides: Iterable[str], fixed: Collection[str] = ()) -> T:
    """`obj` with each `key=value` of `overrides` applied in order, parsed into the field's
    type. `fixed`: top-level fields that may not be set. Raises FdInputError on unknown keys
    or unparsable values. Validation is the caller's (after all overrides)."""
    for item in overrides:
        key, text = split_override(item)
        path = resolve_key(type(obj), key, fixed)
        obj = replace_path(obj, path, parse_value(text, value_paths(type(obj))[path], key))
    return obj


def from_jsonable(cls: type[T], record: Any, where: str = "config") -> T:
    """Inverse of `pipeline.io.to_jsonable` for settings class `cls`, strict: an unknown key
    or a missing field is an FdInputError naming it (`where`: the record's name)."""
    return _from_json(record, cls, where, "")


def _from_json(value: Any, tp: Any, where: str, path: str) -> Any:
    name = path or "(top level)"
    if _is_settings(tp):
        if not isinstance(value, dict):
            raise FdInputError(f"{where}: {name} must be an object, got {value!r}")
        hints = _hints(tp)
        unknown = [k for k in value if k not in hints]
        if unknown:
            raise FdInputError(f"{where}: unknown key {_dotted(path, unknown[0])!r}"
                               + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
        missing = [f.name for f in fields(tp) if f.name not in value]
        if missing:
            raise FdInputError(f"{where}: missing key {_dotted(path, missing[0])!r}"
                               + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
        return tp(**{k: _from_json(v, hints[k], where, _dotted(path, k)) for k, v in value.items()})
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise FdInputError(f"{where}: {name} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(v, args[0], where, path) for v in value)
        if len(value) != len(args):
            raise FdInputError(f"{where}: {name} must have {len(args)} values, got {value!r}")
        return tuple(_from_json(v, a, where, path) for v, a in zip(value, args))
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        if len(args) != 1:
            raise FdInputError(f"{where}: {name}: unsupported field type {tp}")
        return _from_json(value, args[0], where, path)
    if tp is Path and isinstance(value, str):
        return Path(value)
    if _is_enum(tp):
        try:
            return tp(value)
        except ValueError:
            raise FdInputError(f"{where}: {name} = {value!r} is not one of "
                               + ", ".join(repr(e.value) for e in tp)) from None
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp in (bool, int, str) and isinstance(value, tp) and (tp is bool or not isinstance(value, bool)):
        return value
    raise FdInputError(f"{where}: {name} = {value!r} is not a {getattr(tp, '__name__', tp)}")


def _dotted(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def with_missing(record: dict[str, Any], values: dict[tuple[str, str], Any]) -> dict[str, Any]:
    """`record` with each (section, key) of `values` it lacks (in the sections it has) set: the
    migration step of an older record, `values` being what runs of that version used."""
    out = dict(record)
    for (section, key), value in values.items():
        if isinstance(out.get(section), dict) and key not in out[section]:
            out[section] = {**out[section], key: value}
    return out

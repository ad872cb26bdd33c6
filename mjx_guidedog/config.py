"""One config system: frozen (nested) dataclasses, dotted CLI overrides, JSON round trip.

Defaults are never mutated: `override` and `from_dict` return new objects. Every value coming from a
user (a `--set a.b=3` flag or a saved config file) is parsed against the field's declared type and
a problem raises GuidedogInputError naming the key and what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Iterable

from .errors import GuidedogInputError


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_dc_type(t) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _parse(value: Any, typ: Any, key: str, source: str) -> Any:
    """Coerce `value` (a string from the CLI or a JSON value) to the annotated type `typ`."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _parse(value, a, key, source)
            except GuidedogInputError as e:
                errs.append(e.problem)
        raise GuidedogInputError(source, f"{key}: {'; '.join(errs)}")
    if origin is typing.Literal:
        v = value
        if isinstance(v, str) and not all(isinstance(a, str) for a in args):
            v = json.loads(v)
        if v not in args:
            raise GuidedogInputError(source, f"{key}: {value!r} is not one of {list(args)}")
        return v
    if origin is tuple:
        if isinstance(value, str):
            try:
                value = json.loads(value if value.strip().startswith("[") else f"[{value}]")
            except json.JSONDecodeError:
                raise GuidedogInputError(source, f"{key}: {value!r} is not a list like [0.8,1.2]") from None
        if not isinstance(value, (list, tuple)):
            raise GuidedogInputError(source, f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse(v, args[0], key, source) for v in value)
        if len(value) != len(args):
            raise GuidedogInputError(source, f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_parse(v, a, key, source) for v, a in zip(value, args))
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise GuidedogInputError(source, f"{key}: {value!r} is not a boolean (true/false)")
    if typ is int:
        if isinstance(value, bool):
            raise GuidedogInputError(source, f"{key}: expected an integer, got {value!r}")
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise GuidedogInputError(source, f"{key}: {value!r} is not an integer") from None
        if not f.is_integer():
            raise GuidedogInputError(source, f"{key}: {value!r} is not an integer")
        return int(f)
    if typ is float:
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise GuidedogInputError(source, f"{key}: {value!r} is not a number") from None
        if f != f or f in (float("inf"), float("-inf")):
            raise GuidedogInputError(source, f"{key}: {value!r} is not a finite number")
        return f
    if typ is str:
        if not isinstance(value, str):
            raise GuidedogInputError(source, f"{key}: expected a string, got {value!r}")
        return value
    raise GuidedogInputError(source, f"{key}: unsupported config type {typ}")


def _set(cfg, parts: list[str], raw: Any, key: str, source: str):
    if not dataclasses.is_dataclass(cfg):
        raise GuidedogInputError(source, f"{key}: {'.'.join(parts)} is not a config section")
    types_ = _field_types(type(cfg))
    name = parts[0]
    if name not in types_:
        known = ", ".join(sorted(types_))
        raise GuidedogInputError(source, f"unknown config key {key!r} (known at this level: {known})")
    if len(parts) == 1:
        if _is_dc_type(types_[name]):
            if not isinstance(raw, dict):
                raise GuidedogInputError(source, f"{key} is a section; set one of its fields")
            return dataclasses.replace(cfg, **{name: from_dict(types_[name], raw, source, key + ".")})
        return dataclasses.replace(cfg, **{name: _parse(raw, types_[name], key, source)})
    return dataclasses.replace(cfg, **{name: _set(getattr(cfg, name), parts[1:], raw, key, source)})


def _validate(cfg, source: str):
    check = getattr(cfg, "validate", None)
    if check is not None:
        problem = check()
        if problem:
            raise GuidedogInputError(source, problem)


def _validate_tree(cfg, source: str):
    """validate() every config section, the innermost first (as from_dict does)."""
    for f in dataclasses.fields(cfg):
        sub = getattr(cfg, f.name)
        if dataclasses.is_dataclass(sub) and not isinstance(sub, type):
            _validate_tree(sub, source)
    _validate(cfg, source)


def override(cfg, assignments: Iterable[str], source: str = "--set"):
    """Apply 'a.b.c=value' strings to a frozen dataclass config; returns a new config. Each key and
    value is checked as it is read, the sections' cross-field rules once all are applied, so the
    order of the assignments does not matter (`obs_window=16 classifier_window=16` and the
    reverse both hold where the preset's window is 8)."""
    for a in assignments:
        if "=" not in a:
            raise GuidedogInputError(source, f"{a!r} is not of the form key=value")
        key, raw = a.split("=", 1)
        key = key.strip()
        cfg = _set(cfg, key.split("."), raw.strip(), key, source)
    _validate_tree(cfg, source)
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls, data: dict, source: str = "config", prefix: str = ""):
    """Build `cls` from a (possibly partial) dict; missing keys take the defaults."""
    if not isinstance(data, dict):
        raise GuidedogInputError(source, f"{prefix or 'config'} must be a JSON object")
    types_ = _field_types(cls)
    kwargs = {}
    for k, v in data.items():
        if k not in types_:
            raise GuidedogInputError(source, f"unknown config key {prefix + k!r}")
        t = types_[k]
        kwargs[k] = from_dict(t, v, source, prefix + k + ".") if _is_dc_type(t) else _parse(v, t, prefix + k, source)
    obj = cls(**kwargs)
    _validate(obj, source)
    return obj


def save_json(cfg, path: str | Path) -> None:
    """Write the resolved config atomically (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def load_json(cls, path: str | Path):
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise GuidedogInputError(path, "config file not found") from None
    except json.JSONDecodeError as e:
        raise GuidedogInputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    return from_dict(cls, data, str(path))


def diff(a, b, prefix: str = "") -> list[str]:
    """Keys whose values differ between two configs of the same type (for the resume check)."""
    out = []
    da, db = (to_dict(a), to_dict(b)) if dataclasses.is_dataclass(a) else (a, b)
    for k in sorted(set(da) | set(db)):
        va, vb = da.get(k), db.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff(va, vb, prefix + k + ".")
        elif (list(va) if isinstance(va, (list, tuple)) else va) != (list(vb) if isinstance(vb, (list, tuple)) else vb):
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out

"""Config overrides: ``--set field=value`` and config files, checked against the dataclasses' own fields.

A name is a field of the training config (``lr``, ``ema_decay``, ...) or, with a prefix, of a nested
config: ``policy.proprio``, ``policy.latent_scheduler.prediction_type``, ``vae.latent_dim``. The value
is read by the field's declared type: ``int``, ``float``, ``bool`` (true/false), ``str``, a tuple (a
comma list), and ``null`` for a field that may be None. Why types from the dataclass and not JSON alone:
``--set augment=none`` means the string "none", while ``--set max_minutes=null`` means no budget.
A group of fields whose class offers ``named`` (``SchedulerConfig``) also takes a name:
``--set policy.latent_scheduler=epsilon-linear``.

An unknown name or a value the type cannot take is a one-line ``ValueError`` naming it; the
dataclass's own ``__post_init__`` then checks the value's range and its fit with the other fields.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any


def parse_assignments(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """``["lr=6e-4", "policy.proprio=pose"]`` -> ``{"lr": "6e-4", "policy.proprio": "pose"}`` (values as text)."""
    out: dict[str, str] = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name.strip():
            raise ValueError(f"--set {item!r}: give field=value (e.g. --set lr=6e-4)")
        out[name.strip()] = value.strip()
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON object of overrides: ``{"lr": 6e-4, "policy": {"proprio": "pose"}}`` or with dotted names
    (``{"policy.proprio": "pose"}``); nested objects become dotted names."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the config file ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a JSON config file ({e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a config file holds one JSON object of field: value")
    flat: dict[str, Any] = {}

    def walk(prefix: str, d: dict) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[f"{prefix}{k}"] = v

    walk("", raw)
    return {k.removeprefix("training."): v for k, v in flat.items()}


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(name: str, value: Any, hint: Any) -> Any:
    """``value`` (text from --set, or a JSON value) as type ``hint``; a ValueError naming ``name``."""
    args = typing.get_args(hint)
    optional = type(None) in args
    if optional and (value is None or value == "null"):
        return None
    kinds = [a for a in args if a is not type(None)] or [hint]
    errors = []
    for kind in kinds:
        origin = typing.get_origin(kind) or kind
        try:
            if origin is bool:
                if isinstance(value, bool):
                    return value
                if str(value).lower() in ("true", "false"):
                    return str(value).lower() == "true"
                raise ValueError("give true or false")
            if origin is int:
                if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                    raise ValueError("give an integer")
                return int(value) if not isinstance(value, str) else int(value.strip())
            if origin is float:
                if isinstance(value, bool):
                    raise ValueError("give a number")
                return float(value)
            if origin is str:
                if not isinstance(value, str):
                    raise ValueError("give a string")
                return value
            if origin in (tuple, list):
                items = value if isinstance(value, (list, tuple)) else [v for v in str(value).split(",") if v.strip()]
                inner = typing.get_args(kind)
                item_hint = inner[0] if inner else str
                return tuple(_coerce(name, v.strip() if isinstance(v, str) else v, item_hint) for v in items)
            if origin is dict:
                if isinstance(value, dict):
                    return value
                parsed = json.loads(value)
                if not isinstance(parsed, dict):
                    raise ValueError("give a JSON object")
                return parsed
        except (ValueError, TypeError, json.JSONDecodeError) as e:
            errors.append(str(e))
            continue
        errors.append(f"unsupported type {kind}")
    expected = " or ".join(getattr(k, "__name__", str(k)) for k in kinds) + (" or null" if optional else "")
    raise ValueError(f"{name}={value!r}: not a valid {expected}")


def apply(target, overrides: dict[str, Any], prefix: str = "", fixed: dict[str, str] | None = None):
    """A copy of the dataclass ``target`` with ``overrides`` (dotted names relative to it) applied and its
    ``__post_init__`` run again. ``fixed``: names that may not be set, each with the reason."""
    fixed = fixed or {}
    changes: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    hints = _field_types(type(target))
    names = {f.name for f in dataclasses.fields(target)}
    for name, value in overrides.items():
        head, dot, rest = name.partition(".")
        full = prefix + name
        if head not in names:
            raise ValueError(f"unknown field {full!r}; {prefix.rstrip('.') or 'the training config'} has: "
                             f"{', '.join(sorted(n for n in names if n not in fixed))}")
        if head in fixed:
            raise ValueError(f"{full} cannot be set: {fixed[head]}")
        if dot:
            sub = getattr(target, head)
            if not dataclasses.is_dataclass(sub):
                raise ValueError(f"unknown field {full!r}: {prefix}{head} has no fields")
            nested.setdefault(head, {})[rest] = value
        else:
            current = getattr(target, head)
            if dataclasses.is_dataclass(current):
                named = getattr(type(current), "named", None)
                if named is None or not isinstance(value, str):
                    raise ValueError(f"{full} is a group of fields: set {full}.FIELD")
                try:  # a named group (e.g. policy.latent_scheduler=epsilon-linear)
                    changes[head] = named(value)
                except ValueError as e:
                    raise ValueError(f"{full}: {e}") from None
            else:
                changes[head] = _coerce(full, value, hints[head])
    for head, sub in nested.items():
        changes[head] = apply(getattr(target, head), sub, prefix=f"{prefix}{head}.")
    try:
        return dataclasses.replace(target, **changes)
    except TypeError as e:  # a field the dataclass does not take in its constructor
        raise ValueError(f"{prefix}: {e}") from None


def split(overrides: dict[str, Any], groups: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """``{"lr": .., "policy.proprio": ..}`` -> ``{"": {"lr": ..}, "policy": {"proprio": ..}}`` for ``groups``."""
    out: dict[str, dict[str, Any]] = {"": {}, **{g: {} for g in groups}}
    for name, value in overrides.items():
        head, dot, rest = name.partition(".")
        if dot and head in groups:
            out[head][rest] = value
        else:
            out[""][name] = value
    return out

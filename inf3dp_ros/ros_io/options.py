"""Request options (a JSON object) -> a library config dataclass, refusing anything doubtful.

Keys are the config's field names (nested dataclass fields take a nested object). Refused with a clear
message: unknown keys, wrong types, NaN or infinite numbers, negative numbers for fields whose default is
non-negative, values outside a ``Literal``'s choices. The config's own ``__post_init__`` / ``validate()``
checks run too.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

from ..errors import InputError


def parse_options(text: str) -> dict[str, Any]:
    """``""`` -> ``{}``; otherwise a JSON object."""
    if not text or not text.strip():
        return {}
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"options_json is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise InputError("options_json must be a JSON object, e.g. {\"epochs\": 100}")
    return d


def _check_number(name: str, v: Any, default: Any) -> None:
    if isinstance(v, bool):
        return
    if isinstance(v, (int, float)):
        if not math.isfinite(float(v)):
            raise InputError(f"option {name} = {v} is not a finite number")
        if isinstance(default, (int, float)) and not isinstance(default, bool) and default >= 0 and v < 0:
            raise InputError(f"option {name} = {v} must not be negative")


def build_config(cls: type, options: dict[str, Any], prefix: str = "", base: Any = None) -> Any:
    """An instance of dataclass ``cls`` (or a copy of ``base``) with ``options`` applied and checked."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    obj = base if base is not None else cls()
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    changes: dict[str, Any] = {}
    for key, val in options.items():
        name = f"{prefix}{key}"
        if key not in fields:
            raise InputError(f"unknown option {name!r}; valid: {', '.join(sorted(fields))}")
        cur = getattr(obj, key)
        hint = hints.get(key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise InputError(f"option {name} must be an object with fields of {type(cur).__name__}")
            changes[key] = build_config(type(cur), val, prefix=name + ".", base=cur)
            continue
        changes[key] = _coerce(name, val, cur, hint)
    try:
        new = dataclasses.replace(obj, **changes)
    except (ValueError, TypeError) as e:
        raise InputError(f"invalid options: {e}") from None
    validate = getattr(new, "validate", None)
    if callable(validate):
        try:
            validate()
        except (ValueError, TypeError) as e:
            raise InputError(f"invalid options: {e}") from None
    return new


def _coerce(name: str, val: Any, cur: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        if val not in choices:
            raise InputError(f"option {name} = {val!r} is not one of {', '.join(map(repr, choices))}")
        return val
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        _check_number(name, val, cur)
    if isinstance(cur, bool):
        if not isinstance(val, bool):
            raise InputError(f"option {name} must be true or false")
        return val
    if isinstance(cur, float):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise InputError(f"option {name} must be a number")
        return float(val)
    if isinstance(cur, int):
        if isinstance(val, bool) or not isinstance(val, (int, float)) or float(val) != int(val):
            raise InputError(f"option {name} must be an integer")
        return int(val)
    if isinstance(cur, str):
        if not isinstance(val, str):
            raise InputError(f"option {name} must be a string")
        return val
    if isinstance(cur, tuple) or origin is tuple:
        if not isinstance(val, (list, tuple)):
            raise InputError(f"option {name} must be a list")
        for i, v in enumerate(val):
            _check_number(f"{name}[{i}]", v, 0 if isinstance(v, (int, float)) and cur and all(
                isinstance(c, (int, float)) and c >= 0 for c in cur) else None)
        return tuple(val)
    if cur is None and isinstance(val, (int, float)) and not isinstance(val, bool):
        return val
    return val

"""Filling a ROS message from YAML values the way ``ros2 service call`` / ``ros2 topic pub`` do, refusing what does
not fit the field's type (an :class:`~inf3dp_ros.errors.InputError` naming the field).

Jazzy's ``rosidl_runtime_py.set_message_fields`` converts every value with the field's Python type
(``float(value)``, ``int(value)``, ``str(value)``): a numeric string such as ``1e9`` (which PyYAML reads as a
string: YAML 1.1 floats need a dot) becomes a number and ``model_path: 5`` becomes ``"5"``. The same here, with
what that conversion would get wrong refused instead: text that is no number for a number field, a fraction or
an out-of-range value for an integer field, anything but ``true``/``false`` for a boolean (``bool("false")`` is
true), a YAML null, a list or mapping for a single value, a wrong length for a fixed-size array or a bounded
sequence. Non-finite floats (``.nan``, ``.inf``) are passed on as ``ros2`` does: the service decides.

The generated message classes are only inspected (``get_fields_and_field_types``); nothing here imports rclpy.
"""

from __future__ import annotations

import importlib
import math
import re
from typing import Any

from ..errors import InputError

_INT_RANGES = {f"{s}int{b}": ((0, 2**b - 1) if s == "u" else (-(2 ** (b - 1)), 2 ** (b - 1) - 1))
               for s in ("", "u") for b in (8, 16, 32, 64)}
_INT_RANGES.update({"byte": (0, 255), "octet": (0, 255), "char": (0, 255)})
_FLOATS = {"float": 3.4028234663852886e38, "double": float("inf"), "float32": 3.4028234663852886e38,
           "float64": float("inf")}
_SEQ = re.compile(r"^sequence<(.+?)(?:,\s*(\d+))?>$")
_ARR = re.compile(r"^(.+)\[(\d+)\]$")
_STR = re.compile(r"^w?string(?:<(\d+)>)?$")


def _where(path: str) -> str:
    return f"field {path!r}"


def convert_value(path: str, type_name: str, value: Any, current: Any = None) -> Any:
    """``value`` (from YAML) converted to the ROS type ``type_name`` (as ``get_fields_and_field_types`` names
    it), or InputError naming ``path``."""
    if value is None:
        raise InputError(f"{_where(path)} ({type_name}) has no value (YAML null)")
    m = _SEQ.match(type_name) or _ARR.match(type_name)
    if m:
        elem, n = m.group(1), m.group(2)
        if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
            raise InputError(f"{_where(path)} ({type_name}) must be a list, got {value!r}")
        items = list(value)
        if n is not None:
            n = int(n)
            fixed = type_name.endswith("]")
            if (fixed and len(items) != n) or (not fixed and len(items) > n):
                raise InputError(f"{_where(path)} ({type_name}) must hold {'exactly' if fixed else 'at most'} "
                                 f"{n} values, got {len(items)}")
        out = [convert_value(f"{path}[{i}]", elem, v) for i, v in enumerate(items)]
        if current is not None and hasattr(current, "typecode"):  # array.array of a primitive type
            import array

            return array.array(current.typecode, out)
        if current is not None and hasattr(current, "dtype"):  # numpy array of a fixed-size field
            import numpy as np

            return np.array(out, dtype=current.dtype)
        return out
    if "/" in type_name:
        cls = message_class(type_name)
        msg = cls()
        set_message_fields(msg, value, path + ".")
        return msg
    if type_name in _FLOATS:
        return _to_float(path, type_name, value)
    if type_name in _INT_RANGES:
        return _to_int(path, type_name, value)
    if type_name == "boolean":
        if isinstance(value, bool):
            return value
        raise InputError(f"{_where(path)} (boolean) must be true or false, got {value!r}")
    sm = _STR.match(type_name)
    if sm:
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise InputError(f"{_where(path)} ({type_name}) must be text, got {value!r}")
        text = value if isinstance(value, str) else str(value)
        if sm.group(1) is not None and len(text) > int(sm.group(1)):
            raise InputError(f"{_where(path)} ({type_name}) holds at most {sm.group(1)} characters, got {len(text)}")
        return text
    raise InputError(f"{_where(path)} has the type {type_name!r}, which `inf3dp call` cannot fill")


def _to_float(path: str, type_name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise InputError(f"{_where(path)} ({type_name}) must be a number, got {value!r}")
    try:
        v = float(value)
    except (ValueError, OverflowError):
        raise InputError(f"{_where(path)} ({type_name}) must be a number, got {value!r}") from None
    if math.isfinite(v) and abs(v) > _FLOATS[type_name]:
        raise InputError(f"{_where(path)} ({type_name}) = {value!r} is out of its range (|x| <= "
                         f"{_FLOATS[type_name]:.7g})")
    return v


def _to_int(path: str, type_name: str, value: Any) -> int:
    lo, hi = _INT_RANGES[type_name]
    bad = InputError(f"{_where(path)} ({type_name}) must be an integer in [{lo}, {hi}], got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise bad
    if isinstance(value, str):
        try:
            value = int(value.strip())
        except ValueError:
            raise bad from None
    if isinstance(value, float):
        if not math.isfinite(value) or value != int(value):
            raise bad
        value = int(value)
    if not lo <= value <= hi:
        raise bad
    return value


def message_class(type_name: str):
    """``pkg/Type`` or ``pkg/msg/Type`` -> the generated message class (InputError when not installed)."""
    parts = type_name.split("/")
    pkg, name = parts[0], parts[-1]
    sub = parts[1] if len(parts) == 3 else "msg"
    try:
        return getattr(importlib.import_module(f"{pkg}.{sub}"), name)
    except (ImportError, AttributeError):
        raise InputError(f"unknown message type {type_name!r} (is its package installed?)") from None


def set_message_fields(msg: Any, values: Any, path: str = "") -> Any:
    """Fill ROS message ``msg`` from the mapping ``values`` (nested mappings for nested messages, lists for
    sequences), converting each value to its field's type; unknown fields and values that do not fit are
    refused (InputError naming the field). Returns ``msg``."""
    if not isinstance(values, dict):
        raise InputError(f"{path.rstrip('.') or 'request'}: expected a mapping of field names to values, "
                         f"got {values!r}")
    fields = msg.get_fields_and_field_types()
    for k, v in values.items():
        name = f"{path}{k}"
        if not isinstance(k, str) or k not in fields:
            raise InputError(f"{type(msg).__name__} has no field {name!r}; fields: {', '.join(fields) or '(none)'}")
        cur = getattr(msg, k)
        if hasattr(cur, "get_fields_and_field_types"):
            set_message_fields(cur, v, name + ".")
            continue
        setattr(msg, k, convert_value(name, fields[k], v, cur))
    return msg

"""Message definitions as rosbag2 writes them into MCAP ``ros2msg`` schemas.

The schema data of type ``pkg/msg/Type`` is the text of ``Type.msg`` followed, for each (transitive)
dependency, by a line of 80 ``=``, a line ``MSG: dep_pkg/DepType`` and the dependency's ``.msg`` text.
The ``.msg`` files are found under ``<prefix>/share/<pkg>/msg/`` for each prefix in ``AMENT_PREFIX_PATH``
and the running Python's prefix (where the ROS 2 wheels install them).
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path

from ..errors import InputError

PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "string", "wstring", "time", "duration",
}
SEPARATOR = "=" * 80


def share_dirs() -> list[Path]:
    """Directories searched for ``<pkg>/msg/<Type>.msg`` (``AMENT_PREFIX_PATH`` first, then this Python)."""
    dirs: list[Path] = []
    for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if p:
            dirs.append(Path(p) / "share")
    for p in (sys.prefix, sys.base_prefix):
        dirs.append(Path(p) / "share")
    seen: list[Path] = []
    for d in dirs:
        if d not in seen and d.is_dir():
            seen.append(d)
    return seen


def normalize_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3:
        return name.strip()
    raise InputError(f"not a ROS message type name: {name!r} (expected pkg/msg/Type)")


@functools.cache
def msg_text(type_name: str) -> str:
    """The ``.msg`` file text of ``pkg/msg/Type``."""
    pkg, kind, typ = normalize_type(type_name).split("/")
    for d in share_dirs():
        f = d / pkg / kind / f"{typ}.msg"
        if f.is_file():
            return f.read_text()
    raise InputError(f"no definition found for {type_name} (looked in {', '.join(map(str, share_dirs()))})")


_FIELD = re.compile(r"^\s*([A-Za-z][\w/]*)(?:<=\d+)?(?:\[[^\]]*\])?\s+([A-Za-z]\w*)")


def dependencies(type_name: str, text: str | None = None) -> list[str]:
    """Direct non-primitive field types of ``type_name`` as ``pkg/msg/Type`` (in order of appearance)."""
    pkg = normalize_type(type_name).split("/")[0]
    text = msg_text(type_name) if text is None else text
    out: list[str] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        m = _FIELD.match(line)
        if not m:
            continue
        ftype, rest = m.group(1), line[m.end():]
        if "=" in rest.split()[0:1] or re.match(r"^\s*=", rest):
            continue  # constant
        if ftype in PRIMITIVES:
            continue
        if ftype == "Header":
            dep = "std_msgs/msg/Header"
        elif "/" in ftype:
            dep = normalize_type(ftype)
        else:
            dep = f"{pkg}/msg/{ftype}"
        if dep not in out:
            out.append(dep)
    return out


@functools.cache
def message_definition(type_name: str) -> str:
    """rosbag2-style concatenated definition of ``pkg/msg/Type`` (the MCAP ``ros2msg`` schema data)."""
    type_name = normalize_type(type_name)
    parts = [msg_text(type_name).rstrip("\n")]
    seen = {type_name}
    stack = list(reversed(dependencies(type_name)))
    order: list[str] = []
    while stack:
        dep = stack.pop()
        if dep in seen:
            continue
        seen.add(dep)
        order.append(dep)
        stack.extend(reversed(dependencies(dep)))
    for dep in order:
        pkg, _, typ = dep.split("/")
        parts.append(f"{SEPARATOR}\nMSG: {pkg}/{typ}\n{msg_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


@functools.cache
def type_hash(type_name: str) -> str:
    """RIHS01 type hash of ``pkg/msg/Type`` from the ``.json`` type description shipped beside the ``.msg``
    ("" when not found)."""
    import json

    pkg, kind, typ = normalize_type(type_name).split("/")
    for d in share_dirs():
        f = d / pkg / kind / f"{typ}.json"
        if f.is_file():
            try:
                data = json.loads(f.read_text())
                for h in data.get("type_hashes", []):
                    if h.get("type_name") == f"{pkg}/{kind}/{typ}":
                        return str(h.get("hash_string", ""))
            except (OSError, ValueError):
                return ""
    return ""

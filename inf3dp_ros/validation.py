"""Checks of user input shared by the command line and the ROS services (one place, one wording).

Every check raises :class:`~inf3dp_ros.errors.InputError` with the offending name, the value and the valid
range, before any heavy work starts:

- :func:`check_number` / :func:`check_dataclass`: numbers of an option or of a typed config (finite, in range,
  integers where the field is an ``int``);
- :func:`check_device`: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` that exists on this machine;
- :func:`check_output_dir`: where a new plan may be written (a new or empty directory or an existing plan;
  anything else only when the caller allows it), probed for writing;
- :func:`max_part_height_mm` and :func:`max_nozzle_speed_mm_s`: the bounds the robot models give.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import InputError

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"


# ------------------------------------------------------------------------------------------------
# numbers

@dataclass(frozen=True)
class Range:
    """A closed or open interval of valid values; ``None`` bounds are unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    unit: str = ""

    def text(self) -> str:
        lo = "-inf" if self.lo is None else _fmt(self.lo)
        hi = "inf" if self.hi is None else _fmt(self.hi)
        left = "(" if self.lo_open or self.lo is None else "["
        right = ")" if self.hi_open or self.hi is None else "]"
        what = "an integer in " if self.integer else ""
        return f"{what}{left}{lo}, {hi}{right}{(' ' + self.unit) if self.unit else ''}"

    def contains(self, v: float) -> bool:
        below = self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo))
        above = self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi))
        return not (below or above)


def _fmt(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


POSITIVE = Range(0.0, None, lo_open=True)
NON_NEGATIVE = Range(0.0, None)
COUNT = Range(1, None, integer=True)
"""An integer >= 1 (steps, batch sizes, points)."""
NON_NEGATIVE_COUNT = Range(0, None, integer=True)
FRACTION = Range(0.0, 1.0)


def check_number(name: str, value: Any, rng: Range = Range()) -> float | int:
    """``value`` as a number in ``rng``; InputError naming ``name`` and the valid range otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            import numpy as np

            if isinstance(value, (np.integer, np.floating)) and not isinstance(value, np.bool_):
                value = value.item()
            else:
                raise TypeError
        except TypeError:
            raise InputError(f"{name} = {value!r} must be a number, {rng.text()}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{name} = {value} is not a finite number; valid: {rng.text()}")
    if rng.integer and isinstance(value, float):
        if value != int(value):
            raise InputError(f"{name} = {value} must be an integer, {rng.text()}")
        value = int(value)
    if not rng.contains(value):
        raise InputError(f"{name} = {_fmt(value)} is out of range; valid: {rng.text()}")
    return value


def check_dataclass(obj: Any, ranges: Mapping[str, Range] | None = None, prefix: str = "") -> None:
    """Check every number of the dataclass ``obj`` (nested dataclasses and tuples included): finite, an
    integer where the field is an ``int``, non-negative where the default is, and in ``ranges[name]``
    (dotted names for nested fields) where given."""
    ranges = ranges or {}
    for fname, (integer, nonneg, seq_nonneg) in _field_kinds(type(obj)).items():
        name = f"{prefix}{fname}"
        v = getattr(obj, fname)
        if dataclasses.is_dataclass(v):
            check_dataclass(v, ranges, prefix=name + ".")
            continue
        if isinstance(v, (list, tuple)):
            rng = ranges.get(name, NON_NEGATIVE if seq_nonneg else Range())
            if all(type(x) in (int, float) and math.isfinite(x) and rng.contains(x) for x in v):
                continue  # the common case, without a call per element
            for i, x in enumerate(v):
                if isinstance(x, (int, float)) and not isinstance(x, bool):
                    check_number(f"{name}[{i}]", x, rng)
            continue
        if v is None or isinstance(v, (bool, str)):
            continue
        if name in ranges:
            check_number(name, v, ranges[name])
        elif isinstance(v, (int, float)):
            check_number(name, v, Range(0 if nonneg else None, None, integer=integer))


@functools.cache
def _field_kinds(cls: type) -> dict[str, tuple[bool, bool, bool]]:
    """Per field of dataclass ``cls``: (int default, non-negative number default, non-negative number tuple)."""
    out = {}
    for f in dataclasses.fields(cls):
        d = _default(f)
        number = isinstance(d, (int, float)) and not isinstance(d, bool)
        out[f.name] = (number and isinstance(d, int), number and d >= 0, _nonneg_seq(d))
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        try:
            return f.default_factory()  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - a factory that needs arguments: no default to compare with
            return None
    return None


def _nonneg_seq(d: Any) -> bool:
    return isinstance(d, (list, tuple)) and len(d) > 0 and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0 for x in d)


def check_options(options: Mapping[str, tuple[str, Any]], ranges: Mapping[str, Range]) -> None:
    """Command-line options checked under their own names: ``{"--spacing": ("spacing_mm", value)}`` with the
    config's ``ranges`` (``None`` values are options not given)."""
    for opt, (field_name, value) in options.items():
        if value is not None and field_name in ranges:
            check_number(f"{opt} ({field_name})", value, ranges[field_name])


def check_choice(name: str, value: Any, choices) -> str:
    if value not in tuple(choices):
        raise InputError(f"{name} = {value!r} is not one of {', '.join(map(str, choices))}")
    return value


# ------------------------------------------------------------------------------------------------
# compute device

def check_device(text: str | None, what: str = "device") -> str:
    """``text`` (``None``/``auto``, ``cpu``, ``cuda``, ``cuda:N``; the ``INF3DP_DEVICE`` environment variable
    stands in for ``auto``) checked against this machine: CUDA must be present and ``N`` below the number of
    CUDA devices. Returns the normalised text."""
    raw = text
    req = (text or "auto").strip().lower()
    if req == "auto":
        env = os.environ.get("INF3DP_DEVICE")
        if not env:
            return "auto"
        what, raw, req = "INF3DP_DEVICE", env, env.strip().lower()
        if req == "auto":
            return "auto"
    if req == "cpu":
        return "cpu"
    kind, _, index = req.partition(":")
    if kind != "cuda" or (index and not index.isdigit()) or (_ and not index):
        raise InputError(f"{what} = {raw!r} is not a device; use {DEVICE_CHOICES}")
    import torch

    if not torch.cuda.is_available():
        raise InputError(f"{what} = {raw!r}: CUDA is not available on this machine; use auto or cpu")
    n = torch.cuda.device_count()
    if index and int(index) >= n:
        raise InputError(f"{what} = {raw!r}: this machine has {n} CUDA device(s), cuda:0"
                         f"{f' to cuda:{n - 1}' if n > 1 else ''}")
    return req


# ------------------------------------------------------------------------------------------------
# output directories

def is_plan_dir(path: Path) -> bool:
    from .plan import PLAN_FILE

    return (Path(path) / PLAN_FILE).is_file()


def check_output_dir(out: str | Path, allow_other: bool = False, what: str = "--out") -> Path:
    """Where a new plan may be written, probed for writing (directories the probe creates are removed again).

    Accepted: a new directory, an empty one, an existing plan directory; an existing directory holding
    other files only when ``allow_other`` (``--overwrite``: the plan's files are then written among them,
    none of the others is touched). Refused: an existing file, a path that cannot be created or written."""
    p = Path(out)
    if str(out).strip() == "":
        raise InputError(f"{what} is empty; name a directory")
    if p.exists() and not p.is_dir():
        raise InputError(f"{what} {str(p)!r} is an existing file, not a directory; choose another {what}")
    if p.is_dir() and not is_plan_dir(p):
        try:
            names = sorted(os.listdir(p))
        except OSError as e:
            raise InputError(f"{what} {str(p)!r} cannot be read ({e.strerror})") from None
        if names and not allow_other:
            shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
            raise InputError(f"{what} {str(p)!r} is a directory that holds other files ({shown}) and no plan; "
                             "choose a new or empty directory, or pass --overwrite to write the plan among them "
                             "(none of them is removed)")
    created = []
    q = p
    while not q.exists():
        created.append(q)
        if q.parent == q:
            break
        q = q.parent
    if q.exists() and not q.is_dir():
        raise InputError(f"{what} {str(p)!r} cannot be created: {str(q)!r} is a file")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".inf3dp-write-test.", dir=p)
        os.close(fd)
        os.unlink(probe)
        error = None
    except OSError as e:
        error = e
    for c in created:  # a probe only: the stage creates the directory when it writes
        try:
            c.rmdir()
        except OSError:
            pass
    if error is not None:
        raise InputError(f"{what} {str(p)!r} cannot be written ({error.strerror or error}); "
                         f"choose another {what}") from None
    return p


# ------------------------------------------------------------------------------------------------
# robot bounds

def max_part_height_mm(robot: str | None = None) -> float:
    """Tallest part (mm) whose top the nozzle of ``robot`` (``None``: any known robot) can reach with the part
    on the robot's base plane: the shoulder joint's height plus the arm's reach from it. While printing, the
    tool axis points from the tip up into the head (the head comes from above), so the tip is never above
    the flange, which the reach bounds. A necessary condition only: a shorter part may still not be
    reachable everywhere (the trajectory stage's placement search says)."""
    from .printer.arm import ROBOTS, get_robot

    specs = [get_robot(robot)] if robot else list(ROBOTS.values())
    return max((s.d[0] + s.reach_m) * 1e3 for s in specs)


def max_nozzle_speed_mm_s(robot: str, joint_velocity_scale: float = 1.0) -> float:
    """Upper bound (mm/s) of the nozzle tip's speed on ``robot``: every joint at its velocity limit (times
    ``joint_velocity_scale``) times the largest distance of the tip from that joint's axis (the link lengths
    after it and the extruder's length, from the DH table). No commanded speed above it can be reached
    anywhere."""
    from .printer.arm import FLANGE_Z_MM, get_robot

    s = get_robot(robot)
    tool_m = FLANGE_Z_MM * 1e-3
    total = 0.0
    for i in range(6):
        lever = sum(abs(a) for a in s.a[i:]) + sum(abs(d) for d in s.d[i + 1:]) + tool_m
        total += abs(s.v_max[i]) * joint_velocity_scale * lever
    return total * 1e3


def height_range(robot: str | None = None) -> Range:
    name = robot or "any supported robot"
    return Range(0.0, round(max_part_height_mm(robot), 1), lo_open=True, unit=f"mm (the reach of {name})")

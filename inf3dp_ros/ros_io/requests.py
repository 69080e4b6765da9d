"""The planner services' requests checked and turned into library calls, without ROS (the nodes translate the
messages and call these; tests call them directly).

A client may send anything: every field is checked here before any work starts (paths under the node's roots,
finite and in-range numbers, known choices, the options JSON against the stage's typed config), and a refusal is
an :class:`~inf3dp_ros.errors.InputError` / :class:`~inf3dp_ros.errors.PlanError` whose message the service
returns with ``success: false``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError, PlanError
from .options import build_config, parse_options

UP_CHOICES = ("x", "y", "z", "-x", "-y", "-z", "auto")


def resolve_under(path: str, root: str, what: str, must_exist: bool = False) -> Path:
    """``path`` (absolute, or relative to ``root``) as an absolute path that lies under ``root``
    (symlinks resolved); InputError otherwise."""
    if not isinstance(path, str) or not path.strip():
        raise InputError(f"{what} is empty")
    if "\x00" in path:
        raise InputError(f"{what} {path!r} contains a NUL character")
    r = Path(os.path.realpath(root))
    p = Path(path)
    if not p.is_absolute():
        p = r / p
    p = Path(os.path.realpath(p))
    if p != r and r not in p.parents:
        raise InputError(f"{what} {path!r} is outside the allowed root {str(r)!r} (parameter); refused")
    if must_exist and not p.exists():
        raise InputError(f"{what} {str(p)!r} does not exist")
    return p


@dataclass
class TrainFieldsJob:
    """A checked ``~/train_fields`` request."""

    model: Path
    plan_dir: Path
    config: Any  # FieldsConfig
    printer: Any = None  # PrinterProfile: the options' "printer" (a bundled name or a profile file), else the default


def train_fields_request(model_path: str, plan_dir: str, height_m: float, up: str, options_json: str,
                         model_root: str, plan_root: str) -> TrainFieldsJob:
    """Check a ``TrainFields`` request: the model a file under ``model_root``; ``plan_dir`` under ``plan_root``,
    new, empty or an existing plan; ``height_m`` finite, 0 (the default) or up to the tallest part a supported
    robot reaches (the ``printer`` option's robot, when given); ``up`` one of x, y, z, -x, -y, -z or auto (the
    pose search; '' = z); the options a valid ``FieldsConfig`` and optionally ``printer``."""
    from ..fields.config import FieldsConfig, preset
    from ..validation import check_output_dir, height_range

    model = resolve_under(model_path, model_root, "model_path", must_exist=True)
    if not model.is_file():
        raise InputError(f"model_path {str(model)!r} is not a file")
    pd = resolve_under(plan_dir, plan_root, "plan_dir")
    options = parse_options(options_json)
    printer_opt = options.pop("printer", None)
    printer = _printer_option(printer_opt, None)
    rng = height_range(printer.robot if printer_opt is not None else None)
    if isinstance(height_m, bool) or not isinstance(height_m, (int, float)) or not math.isfinite(height_m):
        raise InputError(f"height = {height_m!r} m is not a finite number; valid: 0 (the default) or "
                         f"(0, {rng.hi / 1e3:g}] m")
    if height_m < 0 or height_m * 1e3 > rng.hi:
        raise InputError(f"height = {height_m:g} m is out of range; valid: 0 (the default) or (0, {rng.hi / 1e3:g}] m "
                         f"(the reach of any supported robot)")
    up = up or "z"
    if up not in UP_CHOICES:
        raise InputError(f"up = {up!r} must be one of {', '.join(UP_CHOICES)}")
    name = options.pop("preset", None)
    base = None
    if name is not None:
        try:
            base = preset(name)
        except ValueError as e:
            raise InputError(f"option preset: {e}") from None
    cfg = build_config(FieldsConfig, options, base=base)
    extra: dict[str, Any] = {"up": up}
    if height_m > 0:
        extra["height_mm"] = float(height_m) * 1e3
    cfg = dataclasses.replace(cfg, **extra)
    cfg.validate()
    check_output_dir(pd, allow_other=False, what="plan_dir")
    return TrainFieldsJob(model, pd, cfg, printer)


def _printer_option(value: Any, meta: dict | None):
    """The ``printer`` option (a bundled profile's name or a profile file), else the plan's, else the default."""
    from ..printer import resolve_profile

    if value is not None and not isinstance(value, str):
        raise InputError(f"option printer must be a string (a bundled profile or a .toml/.yaml file), got {value!r}")
    return resolve_profile(value, meta)


STAGES = {
    # request -> (config class module, class name, stage needed before, its file, the service making it)
    "generate_waypoints": ("inf3dp_ros.toolpath.config", "ToolpathConfig", "fields", "fields/sdf.pt",
                           "~/train_fields"),
    "plan_motion": ("inf3dp_ros.motion.config", "MotionConfig", "toolpath", "waypoints.npz",
                    "~/generate_waypoints"),
}


def stage_request(request: str, plan_dir: str, options_json: str, plan_root: str,
                  with_printer: bool = False) -> tuple:
    """Check a ``GenerateWaypoints`` / ``PlanMotion`` request: the plan a plan directory under ``plan_root``
    whose previous stage ran, the options a valid config of the stage on the defaults of the ``printer`` option
    (else the printer the plan recorded, else the default profile). Returns ``(plan directory, config)``, and the
    :class:`~inf3dp_ros.printer.PrinterProfile` third with ``with_printer``."""
    import importlib

    from ..plan import Plan

    modname, cls, need, fname, service = STAGES[request]
    options = parse_options(options_json)
    pd = resolve_under(plan_dir, plan_root, "plan_dir", must_exist=True)
    plan = Plan.load(pd)
    if not plan.has_stage(need) and not (pd / fname).exists():
        raise PlanError(f"the plan in {pd} has no {need} stage yet ({fname} missing): call {service} first")
    printer = _printer_option(options.pop("printer", None), plan.meta)
    klass = getattr(importlib.import_module(modname), cls)
    base = klass.for_printer(printer) if hasattr(klass, "for_printer") else None
    cfg = build_config(klass, options, base=base)
    return (pd, cfg, printer) if with_printer else (pd, cfg)

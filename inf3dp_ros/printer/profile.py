"""The printer profile: nozzle, bead, layers, waypoint spacing, filament, flow, speeds, extruder and robot.

Every stage takes its defaults from one :class:`PrinterProfile` (explicit options still override them):

* toolpath -- ``bead_width_mm``, ``layer_height_mm``, ``spacing_mm``;
* trajectory -- ``robot``, ``print_speed_mm_s``, ``travel_speed_mm_s``, ``max_flow_mm3_s`` (the nozzle speed is
  lowered where width x height x speed would need more flow than the extruder gives);
* fields -- ``robot`` (its reach bounds the part height);
* the ROS nodes -- ``filament_diameter_mm`` (feed rate from volumetric flow).

Bundled profiles (:data:`PROFILES`) are the paper's two nozzles on the bundled extruder (a Dyze Typhoon with
PLA of 2.85 mm on a UR5e); a user profile is a TOML or YAML file with the same keys (see :func:`load_profile`).
"""

from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from ..errors import InputError
from .arm import MOUNT_MM, NOZZLE_MESH, ROBOTS

LAYER_RANGE_OF_D = (0.25, 0.65)
"""Layer heights a nozzle of diameter D prints, as fractions of D (the paper: [0.25 D, 0.65 D])."""


@dataclass(frozen=True)
class Extruder:
    """An extruder body: its mesh in the tool frame (mm, tip at the origin, body along +z) and the pose of the
    flange (``tool0``) in that frame (see :mod:`inf3dp_ros.printer.arm`, where both are defined)."""

    name: str
    mesh: Path
    mount_mm: tuple[tuple[float, ...], ...]
    """4x4 pose of ``tool0`` in the tool frame (mm), row by row."""


EXTRUDERS: dict[str, Extruder] = {
    "rect_nozzle": Extruder("rect_nozzle", NOZZLE_MESH, tuple(tuple(float(v) for v in row) for row in MOUNT_MM)),
}
"""Extruders a profile may name (the bundled one: ``robot/rect_nozzle.ply`` on a 10 mm adapter plate)."""


@dataclass(frozen=True)
class PrinterProfile:
    """One printer: nozzle, bead and layer sizes, waypoint spacing, filament, flow and speed limits, the
    extruder and the robot. Lengths in mm, speeds in mm/s, flow in mm^3/s."""

    name: str
    """Short name (bundled profiles: ``nozzle-2.5``, ``nozzle-1.2``)."""
    nozzle_diameter_mm: float
    """Nozzle orifice diameter D."""
    bead_width_mm: float
    """Nominal bead width (at least D): shell bead width, infill inset."""
    layer_height_mm: float
    """Nominal layer height, within the layer-height range."""
    spacing_mm: float
    """Waypoint spacing along a curve (Δl)."""
    print_speed_mm_s: float
    """Nozzle speed while extruding (lowered where the flow would exceed ``max_flow_mm3_s``)."""
    travel_speed_mm_s: float
    """Nozzle speed on travel moves."""
    max_flow_mm3_s: float
    """Largest volumetric flow the extruder melts and delivers."""
    infill_spacing_mm: float | None = None
    """Mean distance between infill lines (None: twice the bead width); up to 1.5 x the bead width the
    infill is solid."""
    filament_diameter_mm: float = 2.85
    """Filament diameter (feed rate = flow / filament cross-section)."""
    layer_height_range_mm: tuple[float, float] | None = None
    """Smallest and largest layer height the nozzle prints (None: the paper's [0.25 D, 0.65 D])."""
    extruder: str = "rect_nozzle"
    """Extruder body and mount (a name of :data:`EXTRUDERS`)."""
    robot: str = "ur5e"
    """Robot arm (``ur5e``, ``ur5``, ``ur10``)."""
    description: str = ""
    """One line for listings."""

    @property
    def layer_range(self) -> tuple[float, float]:
        """``layer_height_range_mm``, or [0.25 D, 0.65 D]."""
        if self.layer_height_range_mm is not None:
            lo, hi = self.layer_height_range_mm
            return float(lo), float(hi)
        d = self.nozzle_diameter_mm
        return LAYER_RANGE_OF_D[0] * d, LAYER_RANGE_OF_D[1] * d

    @property
    def infill_spacing(self) -> float:
        """``infill_spacing_mm``, or twice the bead width."""
        return float(2.0 * self.bead_width_mm if self.infill_spacing_mm is None else self.infill_spacing_mm)

    @property
    def extruder_model(self) -> Extruder:
        return EXTRUDERS[self.extruder]

    @property
    def filament_area_mm2(self) -> float:
        return math.pi * (0.5 * self.filament_diameter_mm) ** 2

    def validate(self, source: str | None = None) -> PrinterProfile:
        """Refuse (InputError naming the field, and ``source`` or the profile) missing, non-finite, negative or
        inconsistent values; returns ``self``."""
        where = source or f"printer profile {self.name!r}"
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputError(f"{where}: 'name' must be a non-empty string, got {self.name!r}")
        for f in fields(self):
            if f.name in ("name", "extruder", "robot", "description", "layer_height_range_mm"):
                continue
            v = getattr(self, f.name)
            if v is None and f.name == "infill_spacing_mm":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise InputError(f"{where}: '{f.name}' must be a positive number, got {v!r}")
        if self.layer_height_range_mm is not None:
            r = self.layer_height_range_mm
            ok = (isinstance(r, (tuple, list)) and len(r) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in r))
            if not ok or not 0 < r[0] < r[1]:
                raise InputError(f"{where}: 'layer_height_range_mm' must be two numbers 0 < lo < hi, got {r!r}")
        d = self.nozzle_diameter_mm
        lo, hi = self.layer_range
        if hi > LAYER_RANGE_OF_D[1] * d * (1 + 1e-9):
            raise InputError(f"{where}: 'layer_height_range_mm' reaches {hi:g} mm, above 0.65 x the nozzle "
                             f"diameter ({LAYER_RANGE_OF_D[1] * d:g} mm): a nozzle does not print layers that thick")
        if not lo * (1 - 1e-9) <= self.layer_height_mm <= hi * (1 + 1e-9):
            raise InputError(f"{where}: 'layer_height_mm' = {self.layer_height_mm:g} mm is outside the layer-height "
                             f"range [{lo:g}, {hi:g}] mm of the {d:g} mm nozzle")
        if self.bead_width_mm < d * (1 - 1e-9):
            raise InputError(f"{where}: 'bead_width_mm' = {self.bead_width_mm:g} mm is narrower than the nozzle "
                             f"('nozzle_diameter_mm' = {d:g} mm)")
        if self.infill_spacing < self.bead_width_mm:
            raise InputError(f"{where}: 'infill_spacing_mm' = {self.infill_spacing:g} mm is below the bead width "
                             f"('bead_width_mm' = {self.bead_width_mm:g} mm): infill lines would overlap")
        if self.extruder not in EXTRUDERS:
            raise InputError(f"{where}: 'extruder' = {self.extruder!r} is not known; choose one of {sorted(EXTRUDERS)}")
        if self.robot not in ROBOTS:
            raise InputError(f"{where}: 'robot' = {self.robot!r} is not known; choose one of {sorted(ROBOTS)}")
        return self

    def nominal_flow_mm3_s(self) -> float:
        """Flow of a nominal bead at the print speed (width x height x speed)."""
        return self.bead_width_mm * self.layer_height_mm * self.print_speed_mm_s

    def to_dict(self) -> dict[str, Any]:
        """The profile's values (what ``plan.json`` records), with the layer-height range filled in."""
        d = asdict(self)
        d["layer_height_range_mm"] = list(self.layer_range)
        d["infill_spacing_mm"] = self.infill_spacing
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "printer profile") -> PrinterProfile:
        """A validated profile from ``data`` (keys as the fields; InputError naming an unknown or missing key)."""
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a table of settings, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; known keys: "
                             f"{', '.join(sorted(known))}")
        required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
        missing = [k for k in required if k not in data]
        if missing:
            raise InputError(f"{source}: missing key(s) {', '.join(map(repr, missing))}")
        vals = dict(data)
        if isinstance(vals.get("layer_height_range_mm"), list):
            vals["layer_height_range_mm"] = tuple(vals["layer_height_range_mm"])
        for k in ("name", "extruder", "robot", "description"):
            if k in vals and not isinstance(vals[k], str):
                raise InputError(f"{source}: '{k}' must be a string, got {vals[k]!r}")
        return cls(**vals).validate(source)

    def with_overrides(self, **kw) -> PrinterProfile:
        """A validated copy with some values replaced."""
        return replace(self, **kw).validate()


PROFILES: dict[str, PrinterProfile] = {
    "nozzle-2.5": PrinterProfile(
        name="nozzle-2.5", nozzle_diameter_mm=2.5, bead_width_mm=3.0, layer_height_mm=1.0, spacing_mm=2.5,
        infill_spacing_mm=6.0, print_speed_mm_s=20.0, travel_speed_mm_s=80.0, max_flow_mm3_s=80.0,
        description="the paper's 2.5 mm nozzle for larger parts (bunny, statue): layers 0.625-1.625 mm"),
    "nozzle-1.2": PrinterProfile(
        name="nozzle-1.2", nozzle_diameter_mm=1.2, bead_width_mm=1.4, layer_height_mm=0.5, spacing_mm=1.0,
        infill_spacing_mm=4.0, print_speed_mm_s=20.0, travel_speed_mm_s=80.0, max_flow_mm3_s=30.0,
        description="the paper's 1.2 mm nozzle for fine features (TO-connector, fertility): layers 0.3-0.78 mm"),
}
"""Bundled profiles (Dyze Typhoon extruder, PLA 2.85 mm, UR5e). The paper gives the nozzles, the layer range and
the filament; the speeds and flow limits are this project's settings (set your extruder's measured flow)."""

DEFAULT_PROFILE = "nozzle-2.5"
"""The profile every stage uses when none is named."""


def load_profile(path: str | Path) -> PrinterProfile:
    """A user profile from a ``.toml`` or ``.yaml``/``.yml`` file: the keys of :class:`PrinterProfile`, at the top
    level or under a ``[printer]`` table. A missing ``name`` is the file's stem; ``base = "nozzle-2.5"`` starts
    from a bundled profile, so a file need only give what differs."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"printer profile {p}: no such file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"printer profile {p}: cannot read it ({e})") from None
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            raise InputError(f"printer profile {p}: expected a .toml, .yaml or .yml file")
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - tomllib.TOMLDecodeError, yaml.YAMLError
        raise InputError(f"printer profile {p}: not valid {suffix[1:].upper()} ({e})") from None
    if isinstance(data, dict) and set(data) == {"printer"}:
        data = data["printer"]
    if not isinstance(data, dict):
        raise InputError(f"printer profile {p}: expected a table of settings, got {type(data).__name__}")
    data = dict(data)
    base = data.pop("base", None)
    if base is not None:
        if base not in PROFILES:
            raise InputError(f"printer profile {p}: 'base' = {base!r} is not a bundled profile; choose one of "
                             f"{sorted(PROFILES)}")
        start = asdict(PROFILES[base])
        start.pop("name")  # a profile of its own: named after its file unless it says
        start["description"] = f"{PROFILES[base].description} (changed in {p.name})"
        if any(k in data for k in ("nozzle_diameter_mm",)) and "layer_height_range_mm" not in data:
            start["layer_height_range_mm"] = None  # the range follows the new nozzle
        data = {**start, **data}
    data.setdefault("name", p.stem)
    return PrinterProfile.from_dict(data, source=f"printer profile {p}")


def get_profile(name_or_file: str | Path | None = None) -> PrinterProfile:
    """The bundled profile of that name, or the profile in that file; ``None``: the default profile."""
    if name_or_file is None:
        return PROFILES[DEFAULT_PROFILE]
    s = str(name_or_file)
    if s in PROFILES:
        return PROFILES[s]
    if s.lower().endswith((".toml", ".yaml", ".yml")) or Path(s).exists():
        return load_profile(s)
    raise InputError(f"--printer {s!r}: not a bundled profile ({', '.join(sorted(PROFILES))}) nor a .toml/.yaml file")


def add_printer_argument(p, creates_plan: bool = False) -> None:
    """``--printer NAME|FILE`` on a stage's command line."""
    default = (f"default {DEFAULT_PROFILE}" if creates_plan
               else f"default: the printer the plan recorded, else {DEFAULT_PROFILE}")
    p.add_argument("--printer", default=None, metavar="NAME|FILE",
                   help=f"printer profile: {' or '.join(PROFILES)} ({default}), or a .toml/.yaml profile file; "
                        "the stage's defaults (bead width, layer height, spacing, speeds, flow, robot) come from it "
                        "and explicit options override them")


def profile_of_plan(meta: dict[str, Any]) -> PrinterProfile | None:
    """The profile a plan's ``plan.json`` recorded (None when it records none)."""
    d = meta.get("printer")
    if not isinstance(d, dict):
        return None
    return PrinterProfile.from_dict(d, source="the printer recorded in plan.json")


def resolve_profile(name_or_file: str | Path | None, meta: dict[str, Any] | None = None) -> PrinterProfile:
    """``--printer`` when given; else the printer the plan recorded; else the default profile."""
    if name_or_file is not None:
        return get_profile(name_or_file)
    rec = profile_of_plan(meta or {})
    return rec if rec is not None else get_profile(None)

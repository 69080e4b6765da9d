"""The plan directory: one folder per print, shared by every stage.

Layout (each stage adds its files; nothing written by an earlier stage is rewritten by a later one)::

    DIR/plan.json        units, source model, part transform, per-stage config/metrics/timings
    DIR/fields/*.pt      trained fields (SDF, guidance, infill)            -- `inf3dp fields`
    DIR/waypoints.npz    ordered waypoints                                 -- `inf3dp toolpath`
    DIR/motion.npz       print order, tool quaternions, regions            -- `inf3dp motion`
    DIR/trajectory.npz   UR joint trajectory, flow                         -- `inf3dp trajectory`
    DIR/*.png            pictures

Coordinates: the *part frame* is in millimetres with the platform at z = 0; the networks work in the
*normalised* cube [-1, 1]^3, ``x_n = (x_mm - center_mm) / scale_mm``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import PlanError
from .planfiles import atomic_savez, atomic_write_bytes  # noqa: F401 - the stages write through these

PLAN_FILE = "plan.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class PartTransform:
    """Maps the part frame (mm, platform at z=0) to the normalised cube and back."""

    scale_mm: float  # millimetres per normalised unit
    center_mm: tuple[float, float, float]  # part-frame point mapped to the cube's origin
    source_to_part_scale: float = 1.0  # multiply source-file units by this to get mm
    source_to_part_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # added after scaling
    source_to_part_rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    """Rotation (row-major 3x3) applied to the source file's coordinates before scaling (``--up``, the pose)."""

    def to_normalized(self, p_mm: np.ndarray) -> np.ndarray:
        return (np.asarray(p_mm, dtype=np.float64) - np.asarray(self.center_mm)) / self.scale_mm

    def to_mm(self, p_n: np.ndarray) -> np.ndarray:
        return np.asarray(p_n, dtype=np.float64) * self.scale_mm + np.asarray(self.center_mm)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PartTransform:
        return cls(
            scale_mm=float(d["scale_mm"]),
            center_mm=tuple(float(v) for v in d["center_mm"]),
            source_to_part_scale=float(d.get("source_to_part_scale", 1.0)),
            source_to_part_offset=tuple(float(v) for v in d.get("source_to_part_offset", (0, 0, 0))),
            source_to_part_rotation=tuple(float(v) for v in d.get("source_to_part_rotation",
                                                                  (1, 0, 0, 0, 1, 0, 0, 0, 1))),
        )


PART_MESH_FILE = "fields/part_mesh.npz"
"""A mesh input's surface in the part frame (``vertices_mm``, ``faces``), written by the fields stage."""


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


class Plan:
    """A plan directory. Create with :meth:`create`, reopen with :meth:`load`."""

    def __init__(self, root: Path, meta: dict[str, Any]):
        self.root = Path(root)
        self.meta = meta
        self._fields: dict[str, Any] = {}

    # -- creation / loading -------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | Path, source: str, transform: PartTransform, height_mm: float,
               input_kind: str) -> Plan:
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        meta = {
            "format_version": FORMAT_VERSION,
            "units": "mm",
            "source_model": str(source),
            "input_kind": input_kind,
            "height_mm": float(height_mm),
            "transform": transform.to_dict(),
            "stages": {},
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        plan = cls(root, meta)
        plan.save()
        return plan

    @classmethod
    def load(cls, root: str | Path) -> Plan:
        root = Path(root)
        f = root / PLAN_FILE
        if not f.is_file():
            raise PlanError(f"{root} is not a plan directory (no {PLAN_FILE}); run `inf3dp fields` first")
        from .planfiles import damaged

        try:
            meta = json.loads(f.read_bytes().decode("utf-8"))
        except OSError as e:
            raise PlanError(f"cannot read {f} ({e.strerror or e})") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise damaged(f, f"it is not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise damaged(f, "it does not hold a JSON object")
        if "transform" not in meta:
            raise damaged(f, "it has no part transform")
        try:
            tf = PartTransform.from_dict(meta["transform"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise damaged(f, f"its part transform is unusable ({type(e).__name__}: {e})") from None
        vals = [tf.scale_mm, *tf.center_mm, tf.source_to_part_scale, *tf.source_to_part_offset]
        if len(tf.center_mm) != 3 or not np.all(np.isfinite(vals)) or not tf.scale_mm > 0:
            raise damaged(f, "its part transform must hold a positive scale and finite 3-vectors")
        if not isinstance(meta.get("stages", {}), dict):
            raise damaged(f, "its 'stages' entry is not an object")
        h = meta.get("height_mm")
        if h is not None and not (isinstance(h, (int, float)) and not isinstance(h, bool) and np.isfinite(h)):
            raise damaged(f, f"its height_mm = {h!r} is not a finite number")
        return cls(root, meta)

    def save(self) -> None:
        atomic_write_bytes(self.root / PLAN_FILE, json.dumps(_jsonable(self.meta), indent=2).encode())

    # -- stage bookkeeping --------------------------------------------------------------------
    def record_stage(self, name: str, *, config: dict | None = None, metrics: dict | None = None,
                     timings: dict | None = None, files: list[str] | None = None) -> None:
        """Store a stage's config, metrics (numbers), timings (seconds) and output files."""
        self.meta.setdefault("stages", {})[name] = {
            "config": config or {},
            "metrics": metrics or {},
            "timings_s": timings or {},
            "files": files or [],
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        self.save()

    def record_printer(self, stage: str, printer: dict[str, Any]) -> None:
        """Record the printer profile (``PrinterProfile.to_dict()``) that ``stage`` ran with: ``plan.json``'s
        ``printer`` (the latest; later stages default to it) and the stage's ``printer`` name."""
        self.meta["printer"] = dict(printer)
        if stage in self.meta.get("stages", {}):
            self.meta["stages"][stage]["printer"] = printer.get("name")
        self.save()

    def stage(self, name: str) -> dict[str, Any]:
        try:
            return self.meta["stages"][name]
        except KeyError:
            raise PlanError(f"the plan in {self.root} has no '{name}' stage yet") from None

    def has_stage(self, name: str) -> bool:
        return name in self.meta.get("stages", {})

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    @property
    def transform(self) -> PartTransform:
        return PartTransform.from_dict(self.meta["transform"])

    # -- fields -------------------------------------------------------------------------------
    def field(self, name: str):
        """The trained field ``name`` (``"sdf"``, ``"guidance"``, ``"infill_0"``...), normalised coords."""
        if name not in self._fields:
            from .fields.io import load_field

            f = self.path("fields", f"{name}.pt")
            if not f.is_file():
                raise PlanError(f"the plan in {self.root} has no field '{name}' ({f} missing)")
            self._fields[name] = load_field(f)
        return self._fields[name]

    def infill_names(self) -> list[str]:
        d = self.path("fields")
        return sorted(p.stem for p in d.glob("infill_*.pt")) if d.is_dir() else []

    def _eval(self, name: str, points_mm: np.ndarray, batch: int = 65536) -> np.ndarray:
        import torch

        pts = np.asarray(points_mm, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be an (N, 3) array in mm, got shape {pts.shape}")
        field = self.field(name)
        xn = self.transform.to_normalized(pts)
        if name == "sdf":
            # the networks are trained on the normalised cube only; outside it, use the value at the
            # nearest point of the cube plus the distance to it (correct sign, bounded error)
            inside = np.clip(xn, -1.0, 1.0)
            extra = np.linalg.norm(xn - inside, axis=1)
            xn = inside
        out = np.empty(len(xn), dtype=np.float64)
        dev = next(field.parameters()).device if any(True for _ in field.parameters()) else torch.device("cpu")
        with torch.no_grad():
            for i in range(0, len(xn), batch):
                x = torch.as_tensor(xn[i:i + batch], dtype=torch.float32, device=dev)
                out[i:i + batch] = field(x).reshape(-1).double().cpu().numpy()
        return out + extra if name == "sdf" else out

    def sdf(self, points_mm: np.ndarray) -> np.ndarray:
        """Signed distance (mm, negative inside) at (N, 3) part-frame points in mm.

        Outside the normalised cube (the region the field was trained on) the value is that at the nearest
        point of the cube plus the distance to it."""
        return self._eval("sdf", points_mm) * self.transform.scale_mm

    def guidance(self, points_mm: np.ndarray) -> np.ndarray:
        """Guidance field g at (N, 3) part-frame points in mm (dimensionless, normalised-domain units);
        meaningful inside the part."""
        return self._eval("guidance", points_mm)

    def infill(self, k: int, points_mm: np.ndarray) -> np.ndarray:
        """Infill field psi_k at (N, 3) part-frame points in mm."""
        return self._eval(f"infill_{k}", points_mm)

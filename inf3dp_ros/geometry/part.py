"""Loading a part: a triangle mesh (OBJ/STL/PLY/OFF/GLB via trimesh) or a point cloud with normals
(``.xyz``/``.pts``/``.txt``: rows ``x y z nx ny nz``, normals of any non-zero length).

The input is first made one closed solid (:mod:`~inf3dp_ros.geometry.repair`: seams merged, holes closed,
bodies joined or refused, scan normals normalised and oriented; each change is listed in ``Part.notes``).
The part is rotated so that the chosen ``up`` axis becomes +z (``up="auto"``: the best pose that
:func:`~inf3dp_ros.geometry.pose.search_pose` finds, kept in ``Part.pose``; ``rotation``: a given one),
scaled to ``height_mm`` (the height in that pose), placed with its
lowest point on the platform (z = 0) and centred over the origin in x and y. The normalised cube
[-1, 1]^3 used by the networks is centred on the part's bounding box and leaves ``margin`` free space
around the longest side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import InputError
from ..plan import PartTransform
from .pose import PoseConfig, PoseResult, search_pose
from .repair import RepairConfig, clean_mesh, clean_normals

MESH_SUFFIXES = {".obj", ".stl", ".ply", ".off", ".glb", ".gltf"}
POINT_SUFFIXES = {".xyz", ".pts", ".txt", ".npts"}

_UP = {
    "z": np.eye(3),
    "-z": np.diag([1.0, -1.0, -1.0]),
    "y": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),  # y -> z, z -> -y
    "-y": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
    "x": np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]]),
    "-x": np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]]),
}


@dataclass
class PartConfig:
    """How a model file becomes a part on the platform."""

    height_mm: float = 150.0
    """Physical height of the printed part (mm) after scaling."""
    up: Literal["x", "y", "z", "-x", "-y", "-z", "auto"] = "z"
    """Axis of the source file that points up on the platform; ``auto``: search the pose (``pose``)."""
    margin: float = 0.9
    """The part's longest half-extent maps to this fraction of the normalised half-cube."""
    rotation: tuple[float, ...] | None = None
    """A file -> part rotation (9 numbers, row-major) used instead of ``up`` (a pose found earlier)."""
    pose: PoseConfig = field(default_factory=PoseConfig)
    """The pose search's settings (``up="auto"``)."""
    repair: RepairConfig = field(default_factory=RepairConfig)


@dataclass
class Part:
    """A part in the part frame (mm) with its normalisation."""

    kind: Literal["mesh", "points"]
    source: str
    transform: PartTransform
    vertices_mm: np.ndarray | None = None  # (V, 3) mesh vertices in the part frame
    faces: np.ndarray | None = None  # (F, 3)
    points_mm: np.ndarray | None = None  # (N, 3) scan points in the part frame
    normals: np.ndarray | None = None  # (N, 3) unit normals of the scan points
    config: PartConfig = field(default_factory=PartConfig)
    notes: list[str] = field(default_factory=list)  # what the loader repaired
    pose: PoseResult | None = None  # the pose search (up="auto")

    @property
    def is_mesh(self) -> bool:
        return self.kind == "mesh"

    def vertices_n(self) -> np.ndarray:
        return self.transform.to_normalized(self.vertices_mm)

    def mesh_n(self):
        """The mesh in normalised coordinates (trimesh.Trimesh, not processed)."""
        import trimesh

        return trimesh.Trimesh(self.vertices_n(), self.faces, process=False)

    def bounds_mm(self) -> np.ndarray:
        p = self.vertices_mm if self.is_mesh else self.points_mm
        return np.stack([p.min(0), p.max(0)])

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` surface points (normalised coords) with unit outward normals."""
        if self.is_mesh:
            import trimesh

            mesh = self.mesh_n()
            pts, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
            return np.asarray(pts), np.asarray(mesh.face_normals[fid])
        idx = rng.integers(0, len(self.points_mm), size=n)
        return self.transform.to_normalized(self.points_mm[idx]), self.normals[idx]


def _fail(path: Path, why: str) -> InputError:
    return InputError(f"{path}: {why}")


TEXT_MESH_SUFFIXES = {".obj", ".off"}


def _is_binary_garbage(data: bytes) -> bool:
    """More than 1 % control bytes (other than tab, newline, carriage return, form feed): not a text file."""
    sample = data[:65536]
    ctrl = sum(1 for b in sample if b < 32 and b not in (9, 10, 12, 13)) + sample.count(127)
    return ctrl > 0.01 * max(len(sample), 1)


def _sniff_mesh(path: Path, data: bytes) -> bytes | None:
    """Refuse a file that cannot be the mesh format its suffix names (before trimesh guesses at it); returns
    the text re-encoded as UTF-8 where a text format was written in another 8-bit encoding, else ``None``."""
    suffix = path.suffix.lower()
    text_like = suffix in TEXT_MESH_SUFFIXES
    if suffix == ".stl":
        n = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
        if n >= 1 and len(data) == 84 + 50 * n:
            return None  # binary STL
        if data.lstrip()[:5].lower() != b"solid" or _is_binary_garbage(data):
            expect = f"{84 + 50 * n} bytes for the {n} triangles its header announces" if n >= 0 else "at least 84"
            raise _fail(path, f"not an STL file: neither a binary STL (84-byte header + 50 bytes per triangle: "
                              f"{expect}, the file has {len(data)}) nor an ASCII STL (text starting with 'solid')")
        text_like = True
    if text_like:
        if _is_binary_garbage(data):
            raise _fail(path, f"not a valid {suffix[1:].upper()} mesh: it holds binary data, the format is text")
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            return data.decode("latin-1").encode("utf-8")
    return None


def _load_mesh(path: Path):
    import io

    import trimesh

    try:
        data = path.read_bytes()
    except OSError as e:
        raise _fail(path, f"cannot open ({e.strerror})") from e
    recoded = _sniff_mesh(path, data)
    try:
        if recoded is None:
            loaded = trimesh.load(str(path), force="mesh", process=False)
        else:
            loaded = trimesh.load(io.BytesIO(recoded), file_type=path.suffix.lower()[1:], force="mesh",
                                  process=False)
    except ModuleNotFoundError as e:
        raise _fail(path, f"cannot read the mesh: trimesh needs the package {e.name!r} for this file") from e
    except Exception as e:  # trimesh raises many exception types for broken files
        raise _fail(path, f"cannot read the mesh ({type(e).__name__}: {e})") from e
    if not hasattr(loaded, "faces") or loaded.faces is None or len(loaded.faces) == 0:
        raise _fail(path, "the file holds no triangles (empty mesh)")
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64)
    if not np.isfinite(v).all():
        raise _fail(path, f"{int((~np.isfinite(v)).any(1).sum())} vertices contain NaN or infinite coordinates")
    # drop unreferenced vertices and degenerate faces
    used = np.unique(f)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > 1e-14 * max(1.0, float(np.ptp(v, axis=0).max()) ** 2)]
    if len(f) == 0:
        raise _fail(path, "all triangles are degenerate (zero area)")
    return v, f


def _load_points(path: Path):
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except Exception as e:
        raise _fail(path, f"cannot read the point cloud; expected rows 'x y z nx ny nz' ({e})") from e
    if data.size == 0:
        raise _fail(path, "the point cloud is empty")
    if data.shape[1] != 6:
        raise _fail(path, f"expected 6 columns 'x y z nx ny nz', found {data.shape[1]}")
    if not np.isfinite(data).all():
        raise _fail(path, f"{int((~np.isfinite(data)).any(1).sum())} rows contain NaN or infinite values")
    return data[:, :3], data[:, 3:]


def _check_not_flat(path: Path, pts: np.ndarray) -> None:
    """Refuse a model without volume (all its points on a line or in a plane) before any repair."""
    ext = np.ptp(pts, axis=0)
    if ext.max() <= 0 or ext.min() <= 1e-9 * ext.max():
        raise _fail(path, f"the model is degenerate: zero volume (extent {ext.tolist()})")
    if len(pts) >= 3:
        sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
        if sv[-1] <= 1e-9 * sv[0]:
            raise _fail(path, "the model is flat (zero volume): all its points lie in one plane")


def _rotation(cfg: PartConfig) -> np.ndarray | None:
    if cfg.rotation is None:
        return None if cfg.up == "auto" else _UP[cfg.up]
    R = np.asarray(cfg.rotation, dtype=np.float64)
    if R.size != 9 or not np.isfinite(R).all():
        raise InputError(f"rotation must be 9 finite numbers (a 3x3 matrix, row-major), got {list(cfg.rotation)}")
    R = R.reshape(3, 3)
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise InputError("rotation is not a rotation matrix (orthonormal with determinant 1)")
    return R


def load_part(path: str | Path, config: PartConfig | None = None) -> Part:
    """Load and place a part. Raises :class:`InputError` with a clear message for bad input."""
    cfg = config or PartConfig()
    path = Path(path)
    if not (cfg.height_mm > 0 and np.isfinite(cfg.height_mm)):
        raise InputError(f"--height must be a positive number of millimetres, got {cfg.height_mm}")
    if cfg.up not in _UP and cfg.up != "auto":
        raise InputError(f"up axis must be one of {sorted(_UP)} or auto, got {cfg.up!r}")
    R = _rotation(cfg)
    if not path.exists():
        raise _fail(path, "no such file")
    if not path.is_file():
        raise _fail(path, "not a regular file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(1)
    except OSError as e:
        raise _fail(path, f"cannot open ({e.strerror})") from e
    if not head:
        raise _fail(path, "the file is empty")
    suffix = path.suffix.lower()
    if suffix in MESH_SUFFIXES:
        kind = "mesh"
        pts, faces = _load_mesh(path)
        _check_not_flat(path, pts)
        try:
            pts, faces, notes = clean_mesh(pts, faces, cfg.repair, what=str(path))
        except (ValueError, IndexError, RuntimeError, MemoryError) as e:  # a mesh the repairs cannot handle
            raise _fail(path, f"the mesh could not be repaired into a solid ({type(e).__name__}: {e})") from e
        normals = None
    elif suffix in POINT_SUFFIXES:
        kind = "points"
        pts, normals = _load_points(path)
        _check_not_flat(path, pts)
        normals, notes = clean_normals(pts, normals, cfg.repair, what=str(path))
        faces = None
    else:
        raise _fail(path, f"unsupported file type '{suffix}'; use a mesh ({', '.join(sorted(MESH_SUFFIXES))}) "
                          f"or a point cloud with normals ({', '.join(sorted(POINT_SUFFIXES))})")
    pose = None
    if R is None:
        pose = search_pose(pts, faces, normals, cfg.height_mm, cfg.pose)
        R = pose.rotation
    pts = pts @ R.T
    if normals is not None:
        normals = normals @ R.T
    lo, hi = pts.min(0), pts.max(0)
    ext = hi - lo
    if ext.max() <= 0 or ext.min() <= 1e-9 * ext.max():
        raise _fail(path, f"the model is degenerate: zero volume (extent {ext.tolist()})")
    if kind == "mesh":
        import trimesh

        vol = abs(trimesh.Trimesh(pts, faces, process=False).volume)
        if vol <= 1e-9 * float(np.prod(ext)):
            # an open mesh can report a small volume; only reject flat ones
            flat = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
            if flat[-1] <= 1e-9 * flat[0]:
                raise _fail(path, "the mesh is flat (zero volume)")
    if len(pts) < 4:
        raise _fail(path, f"only {len(pts)} points; not a solid")
    s = cfg.height_mm / ext[2]
    offset = -np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]]) * s
    pmm = pts * s + offset
    lo_mm, hi_mm = pmm.min(0), pmm.max(0)
    center = 0.5 * (lo_mm + hi_mm)
    scale = 0.5 * float((hi_mm - lo_mm).max()) / cfg.margin
    tf = PartTransform(scale_mm=scale, center_mm=tuple(float(c) for c in center),
                       source_to_part_scale=float(s), source_to_part_offset=tuple(float(o) for o in offset),
                       source_to_part_rotation=tuple(float(x) for x in R.reshape(-1)))
    if kind == "mesh":
        return Part("mesh", str(path), tf, vertices_mm=pmm, faces=faces, config=cfg, notes=notes, pose=pose)
    return Part("points", str(path), tf, points_mm=pmm, normals=normals, config=cfg, notes=notes, pose=pose)

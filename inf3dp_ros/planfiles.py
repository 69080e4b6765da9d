"""Reading the files of a plan directory: every file is checked before a stage uses it, and a damaged one gives
a :class:`~inf3dp_ros.errors.PlanError` naming the file, what is wrong and the stage command that rewrites it.

``plan.json`` and ``fields/*.pt`` are written by ``inf3dp fields``, ``waypoints.npz`` by ``inf3dp toolpath``,
``motion.npz`` by ``inf3dp motion``, ``trajectory.npz`` by ``inf3dp trajectory`` (the planner and trajectory
nodes' services call the same stages).
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import PlanError

WRITER = {
    "plan.json": ("fields", "~/train_fields"),
    "fields": ("fields", "~/train_fields"),
    "waypoints.npz": ("toolpath", "~/generate_waypoints"),
    "motion.npz": ("motion", "~/plan_motion"),
    "trajectory.npz": ("trajectory", "~/compute_trajectory"),
}
"""File (or folder) of a plan -> (the ``inf3dp`` subcommand, the service) that writes it."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash never leaves a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_savez(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez_compressed`` through a temporary file (atomic replace)."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def plan_root_of(path: Path) -> Path:
    path = Path(path)
    return path.parent.parent if path.parent.name == "fields" else path.parent


def rewrite_hint(path: str | Path) -> str:
    """Which command rewrites ``path`` (a file of a plan directory)."""
    path = Path(path)
    key = "fields" if path.parent.name == "fields" else path.name
    if key not in WRITER:
        return ""
    stage, service = WRITER[key]
    root = plan_root_of(path)
    cmd = f"inf3dp fields MODEL --out {root} --overwrite" if stage == "fields" else f"inf3dp {stage} {root}"
    later = {"fields": " (and the later stages)", "toolpath": " (then the later stages)",
             "motion": " (then the trajectory)"}.get(stage, "")
    return f"`{cmd}` (or the {service} service) rewrites it{later}"


def damaged(path: str | Path, why: str) -> PlanError:
    hint = rewrite_hint(path)
    return PlanError(f"{path} is damaged: {why}" + (f"; {hint}" if hint else ""))


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive ``path`` (no pickled objects), or a PlanError naming the file."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise PlanError(f"cannot read {path} ({e.strerror or e})") from None
    if size == 0:
        raise damaged(path, "it is empty (0 bytes)")
    if head not in (b"PK\x03\x04", b"PK\x05\x06"):
        raise damaged(path, "it is not a NumPy .npz archive")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, RuntimeError) as e:
        msg = str(e) or type(e).__name__
        if "pickle" in msg:
            msg = "an array holds Python objects"
        raise damaged(path, f"it cannot be read (truncated or corrupt: {msg})") from None
    except Exception as e:  # noqa: BLE001 - zlib and zipfile raise further types on corrupt members
        raise damaged(path, f"it cannot be read (truncated or corrupt: {type(e).__name__}: {e})") from None


def check_array(path: Path, d: dict, name: str, shape: tuple, kind: str = "f", finite: bool = True,
                positive: bool = False, required: bool = True) -> np.ndarray | None:
    """``d[name]`` checked: ``shape`` (ints, or None for any length), ``kind`` (``f`` numbers, ``i`` integers,
    ``b`` booleans or 0/1), finite and positive where asked."""
    if name not in d:
        if required:
            raise damaged(path, f"it has no '{name}' array")
        return None
    a = d[name]
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise damaged(path, f"'{name}' has shape {a.shape}, expected {want}")
    if kind == "f" and a.dtype.kind not in "fiub":
        raise damaged(path, f"'{name}' holds {a.dtype} values, expected numbers")
    if kind == "i" and a.dtype.kind not in "iub":
        if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            a = a.astype(np.int64)
        else:
            raise damaged(path, f"'{name}' holds {a.dtype} values, expected integers")
    if kind == "b":
        if a.dtype.kind not in "biuf" or not np.all((a == 0) | (a == 1)):
            raise damaged(path, f"'{name}' must hold booleans")
        a = a.astype(bool)
    if finite and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise damaged(path, f"'{name}' contains {int((~np.isfinite(a)).sum())} NaN or infinite values")
    if positive and a.size and not np.all(a > 0):
        raise damaged(path, f"'{name}' has {int((~(a > 0)).sum())} values that are not positive")
    d[name] = a
    return a


def load_waypoints_file(path: str | Path) -> dict[str, np.ndarray]:
    """``waypoints.npz`` checked: one row per waypoint in every per-waypoint array, finite positions and
    directions, positive bead sizes."""
    path = Path(path)
    d = read_npz(path)
    pos = check_array(path, d, "position", (None, 3))
    n = len(pos)
    if n == 0:
        raise damaged(path, "it holds no waypoints")
    for name, shape, kind, positive in (("direction", (n, 3), "f", False), ("normal", (n, 3), "f", False),
                                        ("tangent", (n, 3), "f", False), ("width", (n,), "f", True),
                                        ("height", (n,), "f", True), ("g", (n,), "f", False),
                                        ("kind", (n,), "i", False), ("layer", (n,), "i", False),
                                        ("curve", (n,), "i", False), ("travel_before", (n,), "b", False)):
        check_array(path, d, name, shape, kind, positive=positive, required=False)
    if "direction" in d:
        nn = np.linalg.norm(d["direction"], axis=1)
        if np.any(nn < 1e-9):
            raise damaged(path, f"{int((nn < 1e-9).sum())} waypoints have a zero printing direction")
    return d


def load_motion_file(path: str | Path, n_waypoints: int) -> dict[str, np.ndarray]:
    """``motion.npz`` checked against the plan's ``n_waypoints``: ``order`` a permutation of them (each index
    once), one finite non-zero quaternion per row, per-row arrays of the same length."""
    path = Path(path)
    d = read_npz(path)
    order = check_array(path, d, "order", (None,), "i")
    m = len(order)
    if m != n_waypoints:
        raise damaged(path, f"'order' has {m} rows but waypoints.npz has {n_waypoints} waypoints (the waypoints "
                            "changed after the motion stage ran?)")
    if m and (order.min() < 0 or order.max() >= n_waypoints):
        raise damaged(path, f"'order' holds indices outside 0..{n_waypoints - 1}")
    counts = np.bincount(order, minlength=n_waypoints)
    if np.any(counts != 1):
        rep, miss = int((counts > 1).sum()), int((counts == 0).sum())
        raise damaged(path, f"'order' must list every waypoint once: {rep} indices repeated, {miss} missing")
    q = check_array(path, d, "quaternion", (m, 4))
    if np.any(np.linalg.norm(q, axis=1) < 1e-6):
        raise damaged(path, "a quaternion is zero")
    check_array(path, d, "region", (m,), "i", required=False)
    check_array(path, d, "collides", (m,), "b", required=False)
    return d

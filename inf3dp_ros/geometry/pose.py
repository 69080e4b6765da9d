"""Pose search: which way up, and which turn about the vertical, a part goes onto the platform.

Candidates: ``directions`` "up" directions on a Fibonacci sphere, the six axes of the file, and the
``rest_poses`` largest faces of the convex hull put down on the platform (the poses a part comes to rest in;
a flat bottom is only flat when exactly down); for each, ``turns`` turns about the vertical. Each is ranked
by a printability estimate from the surface alone
(``samples`` area-weighted surface points with their normals, and an occupancy grid of the solid), the
part scaled to ``height_mm`` along that up direction as the fields stage does. Lower scores are better::

    score = w_overhang * overhang + w_confined * confined + w_base * b0 / (b0 + base)
            + w_away * away + w_size * max(0, radius / max_radius - 1),    b0 = base_fraction * height_mm^2

- ``overhang``: fraction of the surface area facing down more steeply than the support-free angle
  (n·up < -sin(alpha)) above the first ``contact_mm``: what the layers must bend around;
- ``confined``: the surface area at overhangs, each weighted by the share of the directions the head could
  come from that the part blocks (a fraction of the whole surface): rays from the overhang outwards (the 8
  azimuths within 90 degrees of its outward side, all 8 under a flat ceiling, ``descent_deg`` below the
  horizontal, where a head tilted to print the overhang puts its lower edge) that meet the part within
  ``reach_mm``: places the head has to reach into under an overhang, between legs, below a chin;
- ``base``: footprint (mm^2) on the platform: the area of the surface facing down within ``contact_mm`` of the
  platform, projected onto it (what holds the part down while it is printed);
- ``away``: the surface area at overhangs, each weighted by how far its outward side faces away from the robot
  ((1 + cos) / 2 of its angle from the part frame's +x: the robot stands on the -x side; 0 facing the robot,
  1 facing away, where the arm would have to reach over the part), a fraction of the whole surface; this is
  the term the turn about the vertical changes;
- ``radius``: the footprint's half-diagonal (mm), against the ``max_radius_mm`` the arm covers comfortably.

The rotation of the best candidate maps the file's coordinates to the part frame (before scaling):
``p_part = R @ p_file``; :func:`~inf3dp_ros.geometry.part.load_part` applies it as it applies ``--up``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class PoseConfig:
    """Candidates and weights of the pose search (lengths in mm of the scaled part, angles in degrees)."""

    directions: int = 120
    """"Up" directions on a Fibonacci sphere (the six axes of the file are added)."""
    rest_poses: int = 24
    """The largest faces of the convex hull (coplanar triangles merged) tried as the face on the platform."""
    turns: int = 12
    """Turns about the vertical tried per direction (evenly spaced over 360 degrees)."""
    samples: int = 20_000
    """Area-weighted surface samples the estimate uses."""
    ray_samples: int = 1500
    """Overhang samples whose surroundings are probed with rays."""
    grid: int = 48
    """Cells along the longest side of the occupancy grid."""
    support_free_angle_deg: float = 40.0
    """Overhang angle printable without support (the fields stage passes its guidance setting)."""
    contact_mm: float = 2.0
    """Surface within this height of the platform rests on it."""
    base_fraction: float = 0.013
    """The footprint ``b0`` (as a fraction of the part's height squared) at which the base term is half its
    weight: it grows towards ``w_base`` as the footprint shrinks (a part on a point tips over or comes off the
    platform) and falls off as the footprint grows."""
    reach_mm: float = 30.0
    """How far along its axis the head must be free of the part at an overhang (the nozzle's length)."""
    descent_deg: float = 20.0
    """How steeply below the horizontal the head's lower edge reaches out from an overhang (degrees)."""
    max_radius_mm: float = 150.0
    """Footprint half-diagonal beyond which the size term grows."""
    w_overhang: float = 1.0
    w_confined: float = 5.0
    w_base: float = 0.5
    w_away: float = 0.25
    w_size: float = 1.0
    seed: int = 0


@dataclass
class PoseCandidate:
    up: tuple[float, float, float]
    """The file's direction that points up (unit vector, file coordinates)."""
    turn_deg: float
    """Turn about the vertical after that (degrees, counter-clockwise seen from above)."""
    score: float
    overhang: float
    confined: float
    base_area_mm2: float
    away: float
    radius_mm: float

    def rotation(self) -> np.ndarray:
        return rotation_for(np.asarray(self.up), self.turn_deg)


@dataclass
class PoseResult:
    candidates: list[PoseCandidate]
    """Every candidate direction with its best turn, in the order tried."""
    best: int
    """Index of the chosen candidate."""
    config: PoseConfig = field(default_factory=PoseConfig)
    seconds: float = 0.0

    @property
    def chosen(self) -> PoseCandidate:
        return self.candidates[self.best]

    @property
    def rotation(self) -> np.ndarray:
        return self.chosen.rotation()

    def ranking(self) -> list[int]:
        return sorted(range(len(self.candidates)), key=lambda i: self.candidates[i].score)

    def to_dict(self) -> dict:
        return {"chosen": {**asdict(self.chosen), "index": self.best,
                           "rotation": self.rotation.round(12).tolist()},
                "candidates": [asdict(c) for c in self.candidates], "config": asdict(self.config),
                "seconds": self.seconds,
                "score": "w_overhang*overhang + w_confined*confined + w_base*b0/(b0 + base_area) "
                         "(b0 = base_fraction*height^2) "
                         "+ w_away*away + w_size*max(0, radius/max_radius - 1); lower is better"}


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly evenly spread unit vectors."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def rotation_to_z(u: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit ``u`` to +z (a half turn about x for -z)."""
    u = np.asarray(u, dtype=np.float64)
    u = u / np.linalg.norm(u)
    c = float(u[2])
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(u, [0.0, 0.0, 1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def rotation_for(up: np.ndarray, turn_deg: float) -> np.ndarray:
    """File -> part rotation: ``up`` to +z, then ``turn_deg`` about +z."""
    t = math.radians(turn_deg)
    Rz = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
    return Rz @ rotation_to_z(up)


def rest_directions(points: np.ndarray, n: int) -> np.ndarray:
    """Up directions that put the ``n`` largest faces of the convex hull (coplanar triangles merged, normals
    within about 0.5 degree) down on the platform, largest first."""
    from scipy.spatial import ConvexHull, QhullError

    if n <= 0:
        return np.zeros((0, 3))
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        return np.zeros((0, 3))
    nrm = hull.equations[:, :3]
    tri = points[hull.simplices]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    key = np.round(nrm / 0.01).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    tot = np.bincount(inv, weights=area)
    mean = np.stack([np.bincount(inv, weights=area * nrm[:, i]) for i in range(3)], 1)
    order = np.argsort(-tot)[:n]
    up = -mean[order]
    return up / np.linalg.norm(up, axis=1, keepdims=True)


def _samples(points, faces, normals, n: int, rng: np.random.Generator):
    """(P, N, area per sample) from a mesh (area-weighted) or a point cloud (its own points)."""
    if faces is not None:
        import trimesh

        mesh = trimesh.Trimesh(points, faces, process=False)
        p, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        return np.asarray(p), np.asarray(mesh.face_normals[fid]), float(mesh.area) / n
    from scipy.spatial import cKDTree

    idx = rng.choice(len(points), size=min(n, len(points)), replace=False)
    d, _ = cKDTree(points).query(points[idx], k=9)
    per_point = float(np.mean(math.pi * d[:, -1] ** 2 / 8.0))  # area each scan point stands for
    area = per_point * len(points)
    return points[idx], normals[idx], area / len(idx)


def _occupancy(points, faces, normals, cells: int):
    """Boolean grid of the solid over its bounding box (one cell of margin): (grid, origin, cell size)."""
    import igl

    lo, hi = points.min(0), points.max(0)
    h = float((hi - lo).max()) / cells
    lo = lo - h
    shape = np.ceil((hi + h - lo) / h).astype(int) + 1
    axes = [lo[i] + h * (np.arange(shape[i]) + 0.5) for i in range(3)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if faces is not None:
        w = igl.fast_winding_number(np.ascontiguousarray(points, dtype=np.float64),
                                    np.ascontiguousarray(faces, dtype=np.int64), q)
    else:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(points).query(points, k=9)
        a = np.full(len(points), float(np.mean(math.pi * d[:, -1] ** 2 / 8.0)))
        w = igl.fast_winding_number(np.ascontiguousarray(points, dtype=np.float64),
                                    np.ascontiguousarray(normals, dtype=np.float64), a, q)
    return np.asarray(w).reshape(shape) > 0.5, lo, h


def search_pose(points: np.ndarray, faces: np.ndarray | None = None, normals: np.ndarray | None = None,
                height_mm: float = 150.0, cfg: PoseConfig | None = None) -> PoseResult:
    """Rank the candidate poses of a closed mesh (``points`` = vertices, ``faces``) or of a point cloud with
    outward unit ``normals``; returns every candidate's score and the best one (see the module docstring)."""
    import time

    t0 = time.process_time()
    cfg = cfg or PoseConfig()
    rng = np.random.default_rng(cfg.seed)
    pts = np.asarray(points, dtype=np.float64)
    P, N, a = _samples(pts, faces, normals, cfg.samples, rng)
    occ, lo, h = _occupancy(pts, faces, normals, cfg.grid)
    total = a * len(P)
    sin_a = math.sin(math.radians(cfg.support_free_angle_deg))
    descent = math.radians(cfg.descent_deg)
    b0 = cfg.base_fraction * height_mm ** 2
    turns = np.arange(cfg.turns) * (360.0 / max(cfg.turns, 1))
    ups = np.vstack([fibonacci_sphere(cfg.directions), np.eye(3), -np.eye(3), rest_directions(pts, cfg.rest_poses)])
    out = []
    for u in ups:
        u = u / np.linalg.norm(u)
        hv = pts @ u
        lo_u, ext = float(hv.min()), float(np.ptp(hv))
        s = height_mm / ext  # mm per file unit along this up direction
        ht = (P @ u - lo_u) * s
        d = N @ u
        base = (d < 0) & (ht < cfg.contact_mm)
        over = (d < -sin_a) & (ht >= cfg.contact_mm)
        R0 = rotation_to_z(u)
        e1, e2 = R0[0], R0[1]  # file directions that become part x and y before the turn
        # footprint: the part's extent in the horizontal plane
        xy = np.stack([pts @ e1, pts @ e2], 1)
        radius = 0.5 * float(np.linalg.norm(np.ptp(xy, axis=0))) * s
        confined = 0.0
        away = np.zeros(len(turns))
        io = np.flatnonzero(over)
        if len(io):
            if len(io) > cfg.ray_samples:
                io = rng.choice(io, cfg.ray_samples, replace=False)
            w = len(np.flatnonzero(over)) / len(io)  # each kept sample stands for this many
            no, do = N[io], d[io]
            hz = no - do[:, None] * u
            hn = np.linalg.norm(hz, axis=1)
            flat = hn < 1e-3
            hz[flat] = e1
            hz /= np.where(flat, 1.0, hn)[:, None]
            # the head approaches an overhang from its open side, tilted outwards, its lower edge reaching out
            # and down: rays from just outside the surface, `reach_mm` long, `descent` below the horizontal,
            # in the 8 azimuths within 90 degrees of the overhang's outward side (all 8 under a flat ceiling)
            az = np.arange(8) * (math.pi / 4)
            hk = np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2  # (8, 3)
            allowed = ((hz @ hk.T) > 1e-6) | flat[:, None]
            dirs = math.cos(descent) * hk - math.sin(descent) * u
            ts = np.arange(1.5 * h, cfg.reach_mm / s + 1e-12, 0.75 * h)
            start = P[io] + no * (0.75 * h)
            x = start[:, None, None, :] + ts[None, None, :, None] * dirs[None, :, None, :]
            ijk = np.floor((x - lo) / h).astype(int)
            inb = np.all((ijk >= 0) & (ijk < np.array(occ.shape)), axis=-1)
            hit = np.zeros(inb.shape, dtype=bool)
            k = ijk[inb]
            hit[inb] = occ[k[:, 0], k[:, 1], k[:, 2]]
            blocked = hit.any(-1) & allowed  # (M, 8)
            confined = float((blocked.sum(1) / allowed.sum(1)).sum()) * w * a / total
            phi = np.arctan2(hz @ e2, hz @ e1)
            facing = 0.5 * (1.0 + np.cos(phi[None, :] + np.radians(turns)[:, None]))  # 1: towards +x, away
            away = facing.sum(1) * w * a / total
        overhang = float(over.sum()) * a / total
        base_area = float(-d[base].sum()) * a * s * s
        t_best = int(np.argmin(away))
        score = (cfg.w_overhang * overhang + cfg.w_confined * confined
                 + cfg.w_base * b0 / (b0 + base_area)
                 + cfg.w_away * float(away[t_best]) + cfg.w_size * max(0.0, radius / cfg.max_radius_mm - 1.0))
        out.append(PoseCandidate(up=tuple(float(c) for c in u), turn_deg=float(turns[t_best]), score=float(score),
                                 overhang=overhang, confined=confined, base_area_mm2=base_area,
                                 away=float(away[t_best]), radius_mm=radius))
    best = int(np.argmin([c.score for c in out]))
    return PoseResult(out, best, cfg, seconds=time.process_time() - t0)


def pose_picture(path, result: PoseResult) -> None:
    """The ranking as a PNG: every candidate "up" direction on a map of the sphere coloured by its score (the
    chosen one circled), and the ten best with their terms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = result.candidates
    up = np.array([x.up for x in c])
    sc = np.array([x.score for x in c])
    az = np.degrees(np.arctan2(up[:, 1], up[:, 0]))
    el = np.degrees(np.arcsin(np.clip(up[:, 2], -1, 1)))
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [1.3, 1]})
    s = ax0.scatter(az, el, c=sc, cmap="viridis_r", s=40)
    b = result.best
    ax0.scatter([az[b]], [el[b]], s=220, facecolors="none", edgecolors="red", linewidths=2, label="chosen")
    ax0.set_xlabel("azimuth of the file's up direction (deg)")
    ax0.set_ylabel("elevation (deg)")
    ax0.set_title("pose candidates (lower score is better)")
    ax0.legend(loc="lower right")
    fig.colorbar(s, ax=ax0, label="score")
    order = result.ranking()[:10]
    names = ["overhang", "confined", "away"]
    y = np.arange(len(order))
    left = np.zeros(len(order))
    cfg = result.config
    weights = {"overhang": cfg.w_overhang, "confined": cfg.w_confined, "away": cfg.w_away}
    for n in names:
        vals = np.array([weights[n] * getattr(c[i], n) for i in order])
        ax1.barh(y, vals, left=left, label=n)
        left += vals
    rest = np.array([c[i].score for i in order]) - left
    ax1.barh(y, rest, left=left, label="base + size")
    ax1.set_yticks(y, [f"#{i} up ({c[i].up[0]:+.2f}, {c[i].up[1]:+.2f}, {c[i].up[2]:+.2f}) turn {c[i].turn_deg:g}"
                       for i in order], fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xlabel("score")
    ax1.set_title("ten best candidates")
    ax1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

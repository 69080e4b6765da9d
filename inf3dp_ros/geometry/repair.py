"""Turning meshes and scans as users have them into one closed, consistently oriented solid.

Meshes (:func:`clean_mesh`), in this order:

1. vertices at the same position are merged (textured meshes duplicate them along UV seams, STL files at
   every corner), then triangles that became degenerate and repeated triangles are dropped;
2. edges shared by more than two triangles (non-manifold) are refused, naming how many there are;
3. the triangles of each body (connected component) are oriented consistently and every hole (a loop of
   boundary edges) is closed by a fan around the loop's centroid; a body whose holes would add more than
   ``max_fill_fraction`` of its surface is a sheet, not a solid, and is refused;
4. each body is oriented outwards; a body inside another is a cavity when its faces point inwards, and
   otherwise a solid enclosed in solid, which is removed;
5. several bodies: specks under ``speck_fraction`` of the largest body's volume are removed; bodies that
   overlap, touch or nest form one solid (triangles of one body that lie inside another are removed, which
   leaves their union's surface); bodies that stay apart are refused with a list of their sizes: the
   pipeline prints one connected part.

Genus is left as it is (handles and through-holes load unchanged). Point clouds (:func:`clean_normals`):
normals are made unit length (zero normals are refused with a count), flipped where they disagree with
most of their neighbours, and the whole set is turned outwards (where the points farthest from the centre have
inward normals).

Every change is described in the returned notes, which the fields stage records in ``plan.json``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class RepairConfig:
    """Tolerances of the input repairs."""

    merge_tol: float = 1e-7
    """Vertices closer than this fraction of the bounding-box diagonal are one vertex."""
    max_fill_fraction: float = 0.5
    """A body's holes may add at most this fraction of its surface area when they are closed."""
    speck_fraction: float = 1e-3
    """Loose bodies under this fraction of the largest body's volume are removed."""
    touch_tol: float = 2e-3
    """Bodies closer than this fraction of the bounding-box diagonal touch."""
    normal_neighbours: int = 12
    """Neighbours that vote on each scan normal's orientation."""


def _edges(f: np.ndarray) -> np.ndarray:
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def merge_by_position(v: np.ndarray, f: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Vertices within ``tol`` (absolute, by rounding to a grid of that size) merged; faces re-indexed."""
    key = np.round(v / max(tol, 1e-300)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    return v[first], inv[f], len(v) - len(first)


def _components(nv: int, f: np.ndarray) -> tuple[int, np.ndarray]:
    """Per face, the index of its body (faces joined through shared vertices)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = _edges(f)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    n, lab = connected_components(g, directed=False)
    return n, lab[f[:, 0]]


def _orient(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces re-wound so that neighbours agree (trimesh's traversal of the face adjacency)."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    trimesh.repair.fix_winding(m)
    return np.asarray(m.faces, dtype=np.int64)


def _boundary_loops(f: np.ndarray) -> list[list[int]]:
    """Loops of boundary half-edges (each used by one triangle), in the triangles' direction."""
    he = _edges(f)
    key = np.sort(he, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bnd = he[cnt[inv.reshape(-1)] == 1]
    nxt: dict[int, list[int]] = {}
    for a, b in bnd:
        nxt.setdefault(int(a), []).append(int(b))
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop, a = [start], start
        while True:
            outs = nxt.get(a)
            if not outs:
                break
            b = outs.pop()
            if not outs:
                del nxt[a]
            if b == start:
                break
            loop.append(b)
            a = b
        if len(loop) >= 3:
            loops.append(loop)
    return loops


def _area(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def _fill_holes(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Close every boundary loop by a fan around its centroid: (vertices, faces, holes closed, area added)."""
    loops = _boundary_loops(f)
    if not loops:
        return v, f, 0, 0.0
    new_v, new_f = [v], [f]
    n = len(v)
    for loop in loops:
        idx = np.asarray(loop, dtype=np.int64)
        new_v.append(v[idx].mean(0)[None])
        new_f.append(np.stack([np.roll(idx, -1), idx, np.full(len(idx), n)], 1))  # reversed: the hole's side
        n += 1
    v = np.concatenate(new_v)
    added = float(sum(_area(v, fan).sum() for fan in new_f[1:]))
    return v, np.concatenate(new_f), len(loops), added


def _fmt_extent(e: np.ndarray) -> str:
    return " x ".join(f"{x:.4g}" for x in e)


def clean_mesh(v: np.ndarray, f: np.ndarray, cfg: RepairConfig | None = None,
               what: str = "the mesh") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """One closed, outward-oriented solid from a triangle soup (see the module docstring): returns
    ``(vertices, faces, notes)``. Raises :class:`InputError` naming the problem where it cannot."""
    cfg = cfg or RepairConfig()
    notes: list[str] = []
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    v, f, merged = merge_by_position(v, f, cfg.merge_tol * diag)
    if merged:
        notes.append(f"merged {merged} vertices duplicated at the same position (texture seams, per-face vertices)")
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    if len(first) < len(f):
        notes.append(f"removed {len(f) - len(first)} repeated triangles")
        f = f[np.sort(first)]
    if len(f) == 0:
        raise InputError(f"{what}: no triangles are left once repeated and degenerate ones are removed")
    key = np.sort(_edges(f), axis=1)
    _, cnt = np.unique(key, axis=0, return_counts=True)
    if (cnt > 2).any():
        raise InputError(f"{what} is not manifold: {int((cnt > 2).sum())} edges are shared by more than two "
                         "triangles (bodies glued along an edge, or internal faces); repair it in a mesh editor "
                         "(e.g. remesh or 'make manifold') and try again")
    used = np.unique(f)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    n_bodies, lab = _components(len(v), f)
    bodies = []
    holes_total, fill_area = 0, 0.0
    for b in range(n_bodies):
        fb = f[lab == b]
        ub = np.unique(fb)
        rb = -np.ones(len(v), dtype=np.int64)
        rb[ub] = np.arange(len(ub))
        vb, fb = v[ub], _orient(v[ub], rb[fb])
        area = float(_area(vb, fb).sum())
        vb, fb, holes, added = _fill_holes(vb, fb)
        if holes:
            if added > cfg.max_fill_fraction * max(area, 1e-300):
                body = f"{what}: body {b + 1} of {n_bodies}" if n_bodies > 1 else what
                raise InputError(f"{body} is an open surface, not a solid: closing its {holes} hole(s) would add "
                                 f"{100 * added / max(area, 1e-300):.0f} % of its area; give a closed mesh")
            fb = _orient(vb, fb)
            holes_total += holes
            fill_area += added
        bodies.append((vb, fb))
    if holes_total:
        total = sum(float(_area(*b).sum()) for b in bodies)
        notes.append(f"closed {holes_total} hole(s) in the surface ({fill_area / max(total, 1e-300):.2%} of the "
                     "area added)")
    bodies, more = _orient_bodies(bodies)
    notes += more
    if len(bodies) > 1:
        bodies, more = _join_bodies(bodies, cfg, diag, what)
        notes += more
    vs, fs, off = [], [], 0
    for vb, fb in bodies:
        vs.append(vb)
        fs.append(fb + off)
        off += len(vb)
    return np.concatenate(vs), np.concatenate(fs), notes


def _winding(vb: np.ndarray, fb: np.ndarray, q: np.ndarray) -> np.ndarray:
    import igl

    return np.asarray(igl.fast_winding_number(np.ascontiguousarray(vb, dtype=np.float64),
                                              np.ascontiguousarray(fb, dtype=np.int64),
                                              np.ascontiguousarray(q, dtype=np.float64)))


def _inside_fraction(bodies, i: int, j: int) -> float:
    """Share of body ``j``'s probe points (vertices, triangle centres) inside body ``i`` (|winding| > 0.5)."""
    return float(np.mean(np.abs(_winding(*bodies[i], _probe_points(*bodies[j], 64))) > 0.5))


NESTED = 0.98
"""Share of a body's probe points inside another above which it lies inside it (below: they overlap)."""


def _inside(bodies, i: int, j: int) -> bool:
    """Body ``j`` lies inside body ``i`` (all but a few of its probe points do)."""
    return _inside_fraction(bodies, i, j) > NESTED


def _probe_points(vb: np.ndarray, fb: np.ndarray, n: int = 400) -> np.ndarray:
    """The body's vertices (at most ``n``) and the centres of its triangles (at most ``n``)."""
    iv = np.linspace(0, len(vb) - 1, min(len(vb), n)).astype(int)
    jf = np.linspace(0, len(fb) - 1, min(len(fb), n)).astype(int)
    return np.vstack([vb[iv], vb[fb[jf]].mean(1)])


def _distance(q: np.ndarray, vb: np.ndarray, fb: np.ndarray) -> float:
    """Smallest distance from the points ``q`` to the body's surface."""
    import igl

    d2, *_ = igl.point_mesh_squared_distance(np.ascontiguousarray(q, dtype=np.float64),
                                             np.ascontiguousarray(vb, dtype=np.float64),
                                             np.ascontiguousarray(fb, dtype=np.int64))
    return float(np.sqrt(np.min(d2)))


def _orient_bodies(bodies):
    """Each body outwards; inside an odd number of others, an inward body is a cavity (kept) and an outward
    one a solid enclosed in solid (removed: the union does not change). Returns ``(bodies, notes)``."""
    out, flipped, enclosed = [], 0, 0
    for j, (vb, fb) in enumerate(bodies):
        depth = sum(_inside(bodies, i, j) for i in range(len(bodies)) if i != j) if len(bodies) > 1 else 0
        inward = _volume(vb, fb) < 0
        if depth % 2 == 1:
            if not inward:
                enclosed += 1
                continue
        elif inward:
            fb = fb[:, ::-1].copy()
            flipped += 1
        out.append((vb, fb))
    notes = []
    if flipped:
        notes.append(f"turned the faces of {flipped} body(ies) outwards (they pointed inwards)")
    if enclosed:
        notes.append(f"removed {enclosed} body(ies) enclosed in another solid (outward faces: not a cavity)")
    return out, notes


def _join_bodies(bodies, cfg: RepairConfig, diag: float, what: str):
    notes = []
    vol = np.array([abs(_volume(*b)) for b in bodies])
    speck = vol < cfg.speck_fraction * vol.max()
    if speck.any():
        notes.append(f"removed {int(speck.sum())} loose speck(s) under {cfg.speck_fraction:.1%} of the largest "
                     f"body's volume ({int(sum(len(bodies[i][1]) for i in np.flatnonzero(speck)))} triangles)")
        bodies = [b for b, s in zip(bodies, speck) if not s]
        vol = vol[~speck]
    n = len(bodies)
    if n == 1:
        return bodies, notes
    tol = cfg.touch_tol * diag
    lo = np.array([b[0].min(0) for b in bodies])
    hi = np.array([b[0].max(0) for b in bodies])
    probes = [_probe_points(*b) for b in bodies]
    parent = list(range(n))
    nested = set()

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if np.any(lo[i] > hi[j] + tol) or np.any(lo[j] > hi[i] + tol):
                continue
            fij, fji = _inside_fraction(bodies, i, j), _inside_fraction(bodies, j, i)
            if fij > NESTED or fji > NESTED:
                nested.add((i, j))
                parent[root(i)] = root(j)
            elif fij > 0 or fji > 0 or _distance(probes[j], *bodies[i]) < tol or _distance(probes[i], *bodies[j]) < tol:
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    if len(groups) > 1:
        rows = []
        for k, idx in enumerate(sorted(groups.values(), key=lambda g: -sum(vol[i] for i in g))):
            vv = np.concatenate([bodies[i][0] for i in idx])
            rows.append(f"body {k + 1}: {sum(len(bodies[i][1]) for i in idx)} triangles, extent "
                        f"{_fmt_extent(np.ptp(vv, axis=0))} (file units), {sum(vol[i] for i in idx) / vol.sum():.1%} "
                        "of the volume")
        raise InputError(f"{what} holds {len(groups)} separate bodies that do not touch: " + "; ".join(rows)
                         + ". The pipeline prints one connected part: save each body as its own file, or join "
                           "them into one solid")
    # one group: the union's surface is every triangle that lies outside all the other bodies
    out, dropped = [], 0
    for j, (vb, fb) in enumerate(bodies):
        c = vb[fb].mean(1)
        keep = np.ones(len(fb), dtype=bool)
        for i in range(n):
            if i != j and (min(i, j), max(i, j)) not in nested:  # a cavity's faces stay
                keep &= np.abs(_winding(*bodies[i], c)) < 0.5
        dropped += int((~keep).sum())
        out.append((vb, fb[keep]))
    notes.append(f"joined {n} bodies that overlap or touch into one solid"
                 + (f" ({dropped} triangles inside other bodies removed)" if dropped else ""))
    return out, notes


def clean_normals(p: np.ndarray, nrm: np.ndarray, cfg: RepairConfig | None = None,
                  what: str = "the point cloud") -> tuple[np.ndarray, list[str]]:
    """Unit, consistently outward normals of a scan (see the module docstring): ``(normals, notes)``."""
    from scipy.spatial import cKDTree

    cfg = cfg or RepairConfig()
    notes: list[str] = []
    ln = np.linalg.norm(nrm, axis=1)
    zero = ln < 1e-12
    if zero.any():
        raise InputError(f"{what}: {int(zero.sum())} of {len(p)} points have a zero normal (nx = ny = nz = 0); "
                         "give every point a normal, or remove those points")
    n = nrm / ln[:, None]
    off = np.abs(ln - 1.0) > 1e-3
    if off.any():
        notes.append(f"normalised {int(off.sum())} normals that were not unit length")
    k = min(cfg.normal_neighbours, len(p) - 1)
    if k >= 3:
        _, nb = cKDTree(p).query(p, k=k + 1)
        nb = nb[:, 1:]
        flipped = np.zeros(len(p), dtype=bool)
        for _ in range(5):  # neighbours vote; a point flips when most of them point the other way
            vote = np.einsum("ij,ikj->ik", n, n[nb])
            flip = (vote < -0.3).sum(1) > (vote > 0.3).sum(1)
            if not flip.any():
                break
            n[flip] *= -1
            flipped ^= flip
        if flipped.any():
            notes.append(f"flipped {int(flipped.sum())} normals that pointed against their neighbours")
    # outwards as a whole: the points farthest from the centre lie on the convex hull, where an outward
    # normal points away from every point of the solid, the centre included
    c = p.mean(0)
    far = np.argsort(-np.linalg.norm(p - c, axis=1))[: max(10, len(p) // 200)]
    if np.mean(((p[far] - c) * n[far]).sum(1) < 0) > 0.5:
        n = -n
        notes.append("turned every normal around: they pointed into the part")
    return n, notes

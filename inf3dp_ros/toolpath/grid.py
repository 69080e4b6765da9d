"""Grid-based candidates: field evaluation in batches, marching cubes, marching triangles, chaining.

Everything here works in normalised coordinates and is vectorised with numpy (no per-point Python
loops). The marching-triangles step orients each segment consistently (the iso-line of ``f`` on a
triangle runs along ``∇f × n`` where ``n`` is the triangle's counter-clockwise normal), so segments
chain head to tail and every curve gets one direction without any search.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch


# --------------------------------------------------------------------------------------------------
# field evaluation
# --------------------------------------------------------------------------------------------------
class FastSiren(torch.nn.Module):
    """Inference-only evaluation of a SIREN :class:`ScalarField`: ω folded into the weights, fused
    bias-add, in-place sine, and a hand-written reverse pass for the input gradient (no autograd
    graph): faster per CPU-second than ``ScalarField``, with the same results to float rounding."""

    def __init__(self, net, dtype: torch.dtype, device: torch.device):
        super().__init__()
        kw = dict(dtype=dtype, device=device)
        with torch.no_grad():
            self.W = [(lin.weight.to(**kw) * w).contiguous() for lin, w in zip(net.linears[:-1], net.omegas)]
            self.WT = [W.t().contiguous() for W in self.W]
            self.b = [lin.bias.to(**kw) * w for lin, w in zip(net.linears[:-1], net.omegas)]
            self.WL = net.linears[-1].weight.detach().to(**kw).clone()
            self.bL = net.linears[-1].bias.detach().to(**kw).clone()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            h = x
            for WT, b in zip(self.WT, self.b):
                h = torch.addmm(b, h, WT).sin_()
            return torch.addmm(self.bL, h, self.WL.t()).reshape(-1)

    GRAD_CHUNK = 8192
    """Points per reverse pass: the activations of a chunk stay in the CPU's cache."""

    def value_and_grad(self, x: torch.Tensor):
        if len(x) > self.GRAD_CHUNK:
            parts = [self.value_and_grad(x[i:i + self.GRAD_CHUNK]) for i in range(0, len(x), self.GRAD_CHUNK)]
            return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        with torch.no_grad():
            zs, h = [], x
            for WT, b in zip(self.WT, self.b):
                z = torch.addmm(b, h, WT)
                zs.append(z)
                h = torch.sin(z)
            v = torch.addmm(self.bL, h, self.WL.t()).reshape(-1)
            g = None
            for W, z in zip(reversed(self.W), reversed(zs)):
                c = z.cos_()
                g = (c.mul_(self.WL) if g is None else c.mul_(g)) @ W
            return v, g


def prepare_field(field: torch.nn.Module, dtype: torch.dtype, device: torch.device) -> torch.nn.Module:
    """An evaluation copy of ``field`` in ``dtype`` on ``device`` (the original is left untouched):
    :class:`FastSiren` for a plain SIREN-backed ``ScalarField``, a frozen deep copy otherwise."""
    from ..fields.siren import ScalarField, Siren

    if type(field) is ScalarField and isinstance(getattr(field, "net", None), Siren) \
            and field.net.cfg.out_features == 1:
        return FastSiren(field.net, dtype, device)
    f = copy.deepcopy(field).to(device=device, dtype=dtype)
    f.eval()
    for p in f.parameters():
        p.requires_grad_(False)
    return f


def eval_values(field, x: np.ndarray, dtype: torch.dtype, device: torch.device, batch: int) -> np.ndarray:
    """Field values (N,) float64 at normalised points ``x`` (N, 3)."""
    out = np.empty(len(x), dtype=np.float64)
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xt = torch.as_tensor(x[i:i + batch], dtype=dtype, device=device)
            out[i:i + batch] = field(xt).reshape(-1).double().cpu().numpy()
    return out


def eval_values_grads(field, x: np.ndarray, dtype: torch.dtype, device: torch.device,
                      batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Values (N,) and gradients (N, 3), float64, at normalised points ``x``."""
    val = np.empty(len(x), dtype=np.float64)
    grad = np.empty((len(x), 3), dtype=np.float64)
    for i in range(0, len(x), batch):
        xt = torch.as_tensor(x[i:i + batch], dtype=dtype, device=device)
        v, g = field.value_and_grad(xt)
        val[i:i + batch] = v.reshape(-1).double().cpu().numpy()
        grad[i:i + batch] = g.double().cpu().numpy()
    return val, grad


@dataclass
class Grid:
    """A regular grid of nodes ``lo + h * (i, j, k)``, ``shape`` nodes per axis (normalised coords)."""

    lo: np.ndarray  # (3,)
    h: float
    shape: tuple[int, int, int]

    def points(self) -> np.ndarray:
        axes = [self.lo[d] + self.h * np.arange(self.shape[d]) for d in range(3)]
        X, Y, Z = np.meshgrid(*axes, indexing="ij")
        return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)

    def sample(self, field, dtype, device, batch, progress=None) -> np.ndarray:
        """Evaluate ``field`` at every node; returns an array of ``shape`` (float64)."""
        nx, ny, nz = self.shape
        out = np.empty(self.shape, dtype=np.float64)
        axes = [self.lo[d] + self.h * np.arange(self.shape[d]) for d in range(3)]
        Y, Z = np.meshgrid(axes[1], axes[2], indexing="ij")
        yz = np.stack([Y.ravel(), Z.ravel()], axis=1)
        step = max(1, batch // max(1, ny * nz))
        for i in range(0, nx, step):
            xs = axes[0][i:i + step]
            pts = np.concatenate([np.column_stack([np.full(len(yz), x), yz]) for x in xs])
            out[i:i + len(xs)] = eval_values(field, pts, dtype, device, batch).reshape(len(xs), ny, nz)
            if progress is not None:
                progress.check()
        return out

    def sample_band(self, field, dtype, device, batch, progress=None, levels: int = 3,
                    band_cells: float = 2.0) -> tuple[np.ndarray, int]:
        """Evaluate a signed-distance-like ``field`` exactly only near its zero set.

        Coarse-to-fine: a grid ``2**levels`` times coarser is evaluated everywhere; each finer level
        interpolates the previous one and evaluates exactly only the nodes whose interpolated value is
        within ``band_cells`` coarse cell diagonals of zero (the others keep the interpolated value,
        whose sign is right for a distance-like field). Returns the values and the number of exact
        evaluations."""
        from scipy.ndimage import map_coordinates

        hs = [self.h * 2 ** k for k in range(levels, 0, -1)]
        hi = self.lo + self.h * (np.array(self.shape) - 1)
        g0 = Grid(self.lo, hs[0], tuple(int(v) for v in np.ceil((hi - self.lo) / hs[0]).astype(int) + 1))
        vals = g0.sample(field, dtype, device, batch, progress)
        prev, count = g0, int(vals.size)
        for hh in hs[1:] + [self.h]:
            if hh == self.h:
                cur = self
            else:
                cur = Grid(self.lo, hh, tuple(int(v) for v in np.ceil((hi - self.lo) / hh).astype(int) + 1))
            pts = cur.points()
            idx = ((pts - prev.lo) / prev.h).T
            interp = map_coordinates(vals, idx, order=1, mode="nearest")
            need = np.abs(interp) < band_cells * prev.h * np.sqrt(3.0)
            if need.any():
                interp[need] = eval_values(field, pts[need], dtype, device, batch)
                count += int(need.sum())
            vals = interp.reshape(cur.shape)
            prev = cur
            if progress is not None:
                progress.check()
        return vals, count

    def interpolate(self, values: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Trilinear interpolation of node ``values`` at points ``x`` (clamped to the grid)."""
        from scipy.ndimage import map_coordinates

        idx = ((x - self.lo) / self.h).T
        return map_coordinates(values, idx, order=1, mode="nearest")


def marching_cubes(volume: np.ndarray, level: float, grid: Grid, mask: np.ndarray | None = None):
    """Triangle mesh of ``{volume = level}``: vertices (normalised coords) and faces whose
    counter-clockwise normal points towards increasing values. Empty arrays when there is no surface."""
    from skimage.measure import marching_cubes as _mc

    vmin, vmax = float(np.nanmin(volume)), float(np.nanmax(volume))
    if not (vmin < level < vmax) or min(volume.shape) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    try:
        verts, faces, _, _ = _mc(volume, level, spacing=(grid.h,) * 3, mask=mask, allow_degenerate=False)
    except (ValueError, RuntimeError):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    verts = verts.astype(np.float64) + grid.lo
    faces = faces.astype(np.int64)
    if len(faces) and not _mc_faces_point_up():
        faces = faces[:, [0, 2, 1]]
    return verts, faces


_MC_UP: bool | None = None


def _mc_faces_point_up() -> bool:
    """Whether the installed scikit-image orients its marching-cubes faces so that their
    counter-clockwise normal points towards increasing values; found once per process on the distance
    field of a sphere (the convention is the library's, global to every call)."""
    global _MC_UP
    if _MC_UP is None:
        from skimage.measure import marching_cubes as _mc

        ax = np.linspace(-1.0, 1.0, 9)
        X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
        vol = np.sqrt(X ** 2 + Y ** 2 + Z ** 2)
        v, f, _, _ = _mc(vol, 0.6, spacing=(0.25,) * 3, allow_degenerate=False)
        v = v - 1.0
        c = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        _MC_UP = bool(np.mean((c * v[f].mean(axis=1)).sum(axis=1) > 0) > 0.5)
    return _MC_UP


# --------------------------------------------------------------------------------------------------
# marching triangles
# --------------------------------------------------------------------------------------------------
@dataclass
class Segments:
    """Oriented iso-segments on a triangle mesh, sharing nodes between neighbouring triangles."""

    node_pos: np.ndarray  # (M, 3) node positions
    node_level: np.ndarray  # (M,) index into the level list
    node_clip: np.ndarray  # (M,) True for nodes created by clipping (curve ends on the clip surface)
    src: np.ndarray  # (S,) node index where each segment starts
    dst: np.ndarray  # (S,) node index where each segment ends
    tri: np.ndarray  # (S,) triangle of each segment


def contour_segments(verts: np.ndarray, faces: np.ndarray, f: np.ndarray, levels: np.ndarray,
                     clip: np.ndarray | None = None, tri_keep: np.ndarray | None = None,
                     level_clip: tuple[np.ndarray, np.ndarray] | None = None) -> Segments:
    """Iso-segments of the vertex field ``f`` for every value in sorted ``levels`` (vectorised).

    A vertex is "above" a level when ``f > level`` (ties count as below: a symbolic perturbation that
    keeps every segment well defined). Segments run along ``∇f × n`` (``n``: the faces' CCW normal).
    With ``clip`` (a vertex field), only the parts where ``clip < 0`` are kept; cut points become new
    nodes flagged in ``node_clip``. ``tri_keep`` (S-level mask, optional callable result) selects
    triangles per (triangle, level) pair: an array of shape (F, K) is too big, so it is a function.
    ``level_clip`` = (vertex field c, (K,) offsets o): a second clip, per level, keeping the parts where
    ``c - o[level] < 0``; its cut points are not flagged in ``node_clip``.
    """
    levels = np.asarray(levels, dtype=np.float64)
    empty = Segments(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, np.int64),
                     np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(faces) == 0 or len(levels) == 0:
        return empty
    fv = f[faces]  # (F, 3)
    fmin, fmax = fv.min(1), fv.max(1)
    k_lo = np.searchsorted(levels, fmin, side="left")
    k_hi = np.searchsorted(levels, fmax, side="left")
    cnt = np.maximum(k_hi - k_lo, 0)
    total = int(cnt.sum())
    if total == 0:
        return empty
    tri = np.repeat(np.arange(len(faces)), cnt)
    start = np.cumsum(cnt) - cnt
    k = k_lo[tri] + (np.arange(total) - start[tri])
    if tri_keep is not None:
        keep = tri_keep(tri, k)
        tri, k = tri[keep], k[keep]
        if len(tri) == 0:
            return empty
    u = levels[k]
    above = fv[tri] > u[:, None]  # (S, 3)
    na = above.sum(1)
    ok = (na == 1) | (na == 2)
    tri, k, u, above, na = tri[ok], k[ok], u[ok], above[ok], na[ok]
    lone_above = na == 1
    # lone vertex: the one whose label differs from the other two
    lone = np.where(lone_above, np.argmax(above, axis=1), np.argmin(above, axis=1))
    i0 = lone
    i1 = (lone + 1) % 3
    i2 = (lone + 2) % 3
    F = faces[tri]
    r = np.arange(len(tri))
    a1, b1 = F[r, i0], F[r, i1]  # edge (i, j)
    a2, b2 = F[r, i2], F[r, i0]  # edge (k, i)
    V = len(verts)
    K = len(levels)

    def edge_nodes(a, b):
        lo_, hi_ = np.minimum(a, b), np.maximum(a, b)
        key = (lo_ * V + hi_) * K + k
        return key, lo_, hi_

    key1, l1, h1 = edge_nodes(a1, b1)
    key2, l2, h2 = edge_nodes(a2, b2)
    # lone above: segment from edge (i,j) to edge (k,i); lone below: reversed
    s_key = np.where(lone_above, key1, key2)
    d_key = np.where(lone_above, key2, key1)
    keys = np.concatenate([s_key, d_key])
    uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    lo_all = np.concatenate([np.where(lone_above, l1, l2), np.where(lone_above, l2, l1)])[first]
    hi_all = np.concatenate([np.where(lone_above, h1, h2), np.where(lone_above, h2, h1)])[first]
    node_k = np.concatenate([k, k])[first]
    fa, fb = f[lo_all], f[hi_all]
    uu = levels[node_k]
    denom = fb - fa
    t = np.clip(np.where(denom != 0, (uu - fa) / np.where(denom != 0, denom, 1.0), 0.5), 0.0, 1.0)
    pos = verts[lo_all] + t[:, None] * (verts[hi_all] - verts[lo_all])
    S = len(tri)
    src, dst = inv[:S].astype(np.int64), inv[S:].astype(np.int64)
    node_clip = np.zeros(len(uniq), dtype=bool)
    cuts = []  # (node values, flag)
    if clip is not None:
        cuts.append((clip[lo_all] + t * (clip[hi_all] - clip[lo_all]), True))
    if level_clip is not None:
        c, off = level_clip
        cuts.append((c[lo_all] + t * (c[hi_all] - c[lo_all]) - off[node_k], False))
    if cuts:
        src, dst, tri, pos, node_k, node_clip = _clip_segments(src, dst, tri, pos, node_k, node_clip, k, cuts)
    return Segments(pos, node_k, node_clip, src, dst, tri)


def _clip_segments(src, dst, tri, pos, node_k, node_clip, k, cuts):
    """Keep the parts of the segments where every cut's node values are negative; a segment with one end
    outside ends at the first (from its inside end) crossing, a new node flagged with that cut's flag."""
    cs = np.stack([c[0][src] for c in cuts])  # (C, S)
    cd = np.stack([c[0][dst] for c in cuts])
    flags = np.array([c[1] for c in cuts])
    ins, ind = (cs < 0).all(0), (cd < 0).all(0)
    keep = ins | ind
    both = ins & ind
    cut = keep & ~both
    # new nodes at the binding crossing of each cut segment
    cidx = np.nonzero(cut)[0]
    a, b = cs[:, cidx], cd[:, cidx]
    tc = np.clip(a / np.where(a != b, a - b, 1.0), 0.0, 1.0)
    src_in = ins[cidx]
    viol = np.where(src_in[None, :], b >= 0, a >= 0)  # the cuts the outside end violates
    # source inside: the exit is the first crossing; destination inside: the entry is the last one
    key = np.where(viol, np.where(src_in[None, :], tc, -tc), np.inf)
    which = np.argmin(key, axis=0)
    tt = tc[which, np.arange(len(cidx))]
    ps, pd = pos[src[cidx]], pos[dst[cidx]]
    newpos = ps + tt[:, None] * (pd - ps)
    newid = len(pos) + np.arange(len(cidx))
    src = src.copy()
    dst = dst.copy()
    repl_src = ~ins[cidx]  # source outside: replace the source by the cut node
    src[cidx[repl_src]] = newid[repl_src]
    dst[cidx[~repl_src]] = newid[~repl_src]
    pos = np.concatenate([pos, newpos])
    node_k = np.concatenate([node_k, k[cidx]])
    node_clip = np.concatenate([node_clip, flags[which]])
    return src[keep], dst[keep], tri[keep], pos, node_k, node_clip


# --------------------------------------------------------------------------------------------------
# chaining
# --------------------------------------------------------------------------------------------------
@dataclass
class Polylines:
    """Concatenated polylines: curve c is ``points[offsets[c]:offsets[c+1]]``."""

    points: np.ndarray  # (M, 3)
    offsets: np.ndarray  # (C+1,)
    closed: np.ndarray  # (C,) bool
    level: np.ndarray  # (C,) level index
    start_clip: np.ndarray  # (C,) bool: first point lies on the clip surface
    end_clip: np.ndarray  # (C,) bool: last point lies on the clip surface

    @property
    def count(self) -> int:
        return len(self.offsets) - 1

    def sizes(self) -> np.ndarray:
        return np.diff(self.offsets)

    def curve_of_point(self) -> np.ndarray:
        return np.repeat(np.arange(self.count), self.sizes())

    def lengths(self) -> np.ndarray:
        return curve_lengths(self.points, self.offsets, self.closed)

    def select(self, keep: np.ndarray) -> Polylines:
        keep = np.asarray(keep, dtype=bool)
        sizes = self.sizes()
        pmask = np.repeat(keep, sizes)
        new_off = np.concatenate([[0], np.cumsum(sizes[keep])])
        return Polylines(self.points[pmask], new_off, self.closed[keep], self.level[keep],
                         self.start_clip[keep], self.end_clip[keep])

    @staticmethod
    def empty() -> Polylines:
        return Polylines(np.zeros((0, 3)), np.zeros(1, np.int64), np.zeros(0, bool), np.zeros(0, np.int64),
                         np.zeros(0, bool), np.zeros(0, bool))

    @staticmethod
    def concat(parts: list[Polylines]) -> Polylines:
        parts = [p for p in parts if p.count]
        if not parts:
            return Polylines.empty()
        offs, base = [np.zeros(1, np.int64)], 0
        for p in parts:
            offs.append(p.offsets[1:] + base)
            base += p.offsets[-1]
        return Polylines(np.concatenate([p.points for p in parts]), np.concatenate(offs),
                         np.concatenate([p.closed for p in parts]), np.concatenate([p.level for p in parts]),
                         np.concatenate([p.start_clip for p in parts]), np.concatenate([p.end_clip for p in parts]))


def curve_lengths(points: np.ndarray, offsets: np.ndarray, closed: np.ndarray) -> np.ndarray:
    """Length of each curve (closed curves include the closing segment)."""
    C = len(offsets) - 1
    if C == 0:
        return np.zeros(0)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1) if len(points) > 1 else np.zeros(0)
    cs = np.concatenate([[0.0], np.cumsum(seg)])
    last = offsets[1:] - 1
    L = cs[last] - cs[offsets[:-1]]
    close = np.linalg.norm(points[last] - points[offsets[:-1]], axis=1)
    return L + np.where(closed, close, 0.0)


def chain_segments(seg: Segments) -> Polylines:
    """Chain oriented segments into polylines (closed loops and open paths), fully vectorised.

    Each node has at most one outgoing and one incoming segment on a manifold mesh; conflicting
    segments (non-manifold spots) are dropped. Loops are cut at their smallest node id and flagged
    closed; path order comes from pointer jumping (list ranking).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(seg.node_pos)
    if len(seg.src) == 0:
        return Polylines.empty()
    src, dst = seg.src, seg.dst
    nz = src != dst
    src, dst = src[nz], dst[nz]
    succ = np.full(n, -1, dtype=np.int64)
    pred = np.full(n, -1, dtype=np.int64)
    succ[src] = dst
    pred[dst] = src
    good = (succ[src] == dst) & (pred[dst] == src)
    src, dst = src[good], dst[good]
    succ[:] = -1
    pred[:] = -1
    succ[src] = dst
    pred[dst] = src
    used = np.zeros(n, dtype=bool)
    used[src] = True
    used[dst] = True
    nodes = np.nonzero(used)[0]
    g = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    comp_u = comp[nodes]
    # components without a head are loops: cut them at their smallest node
    head = nodes[pred[nodes] == -1]
    has_head = np.zeros(comp.max() + 1, dtype=bool)
    has_head[comp[head]] = True
    loop_comp = ~has_head[comp_u]
    first_node = np.full(comp.max() + 1, n, dtype=np.int64)
    np.minimum.at(first_node, comp_u[loop_comp], nodes[loop_comp])
    cut = np.unique(first_node[np.unique(comp_u[loop_comp])]) if loop_comp.any() else np.zeros(0, np.int64)
    closed_comp = np.zeros(comp.max() + 1, dtype=bool)
    if len(cut):
        closed_comp[comp[cut]] = True
        p = pred[cut]
        succ[p] = -1
        pred[cut] = -1
    # list ranking: distance to the end of the path
    nxt = succ.copy()
    dist = (succ != -1).astype(np.int64)
    active = np.nonzero(nxt != -1)[0]
    while len(active):
        na = nxt[active]
        dist[active] = dist[active] + dist[na]
        nxt[active] = nxt[na]
        active = active[nxt[active] != -1]
    order = nodes[np.lexsort((-dist[nodes], comp_u))]
    comp_sorted = comp[order]
    bounds = np.concatenate([[0], np.nonzero(np.diff(comp_sorted))[0] + 1, [len(order)]])
    cids = comp_sorted[bounds[:-1]]
    first, last = order[bounds[:-1]], order[bounds[1:] - 1]
    return Polylines(seg.node_pos[order], bounds.astype(np.int64), closed_comp[cids], seg.node_level[first],
                     seg.node_clip[first], seg.node_clip[last])

"""Time-varying SDF phi_T(p, x) (paper §5.1, Algorithm 1) and the exact collision check.

A point x is *printed* when the print has reached waypoint p iff it is material (phi(x) < delta, labelled by
the partition field; delta = ``Sequence.material_offset_mm``, half the bead width in the motion stage, as the
shell beads are centred on the surface) and T(x) < T(p); phi below is measured from that offset surface. The
platform (z < 0 mm) is an obstacle at every time. phi_T is
negative exactly on printed material or below the platform, so its sign is the predicate itself; its
magnitude follows Algorithm 1: min(-phi, d_k) over top surfaces of printed regions in
B(p, x) = {l(x) <= k <= l(p)} that are exposed above x (checked with the projected point
x + 2 d_k grad g/|grad g|), with d_k = (g_k - g(x)) / |grad g(x)| and g_k the top of region k printed so far.
The regions tried are k = l(x) and k = l(p) (two projections instead of |B|; any subset of B leaves the
sign unchanged, and these two are the nearest top surfaces in all but contrived cases).

The exact check tests every head point of every waypoint (no sampling) against the predicate, after a
conservative cluster cull (a cluster is skipped only when no material with T < T(p) lies within its
bounding sphere and the sphere is above the platform), done first for groups of clusters (the head's
super-clusters, with their own bounding spheres and min-T grid), then for the clusters of the groups kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .grid import FieldGrid
from .head import HeadClusters
from .quat import quat_to_matrix
from .sequence import Sequence


def printed_mask(x: torch.Tensor, lp: torch.Tensor, gp: torch.Tensor, grid: FieldGrid, seq: Sequence):
    """Printed material at x when the print is at a waypoint with label lp and guidance gp:
    phi(x) < seq.material_offset_mm and T(x) < T(p), compared lexicographically on (l, g). The offset (half
    the bead width; 0 = the part itself) covers the outer half of the shell beads, which are centred on the
    surface. Returns phi measured from that offset surface."""
    phi, g, gg = grid.sample(x)
    phi = phi - seq.material_offset_mm
    lx = seq.label_at(x)
    printed = (phi < 0) & (lx >= 0) & ((lx < lp) | ((lx == lp) & (g < gp)))
    return printed, phi, g, gg, lx


def tv_sdf(x: torch.Tensor, lp: torch.Tensor, gp: torch.Tensor, grid: FieldGrid, seq: Sequence,
           platform: bool = True) -> torch.Tensor:
    """phi_T(p, x) in mm at points ``x`` (..., 3) for waypoints with label ``lp`` and guidance value ``gp``
    (broadcast to x's leading shape). Differentiable w.r.t. x."""
    printed, phi, g, gg, lx = printed_mask(x, lp, gp, grid, seq)
    gn = gg.norm(dim=-1).clamp_min(1e-9)
    cur = phi
    if printed.any():
        lpb = lp.expand_as(lx)
        gpb = gp.expand_as(g)
        # top surfaces of B(p, x) tried: x's own region (its top printed so far) and the current region
        # (its top is the current layer); any subset of B keeps the sign, these two carry the distance
        g_own = torch.where(lx == lpb, gpb, seq.gtop(lx).to(g.dtype))
        for gk in (g_own, gpb):
            dk = (gk - g) / gn
            cand = printed & (dk > 0) & (dk < -cur)
            if not cand.any():
                continue
            xp = x + (2.0 * dk.detach().clamp_min(0))[..., None] * gg.detach() / gn.detach()[..., None]
            pr_proj, *_ = printed_mask(xp, lpb, gpb, grid, seq)
            cur = torch.where(cand & ~pr_proj, -dk, cur)
        cur = torch.where(printed, torch.minimum(cur, torch.full_like(cur, -1e-6)), cur)
    # unprinted material: positive (distance above the current top surface where that is meaningful)
    inside_unprinted = (phi < 0) & ~printed
    above = ((g - gp.expand_as(g)) / gn).clamp_min(1e-6)
    out = torch.where(printed, cur, torch.where(inside_unprinted, above, phi))
    if platform:
        out = torch.minimum(out, x[..., 2].to(out.dtype))
    return out


@dataclass
class CheckResult:
    collides: np.ndarray  # (N,) bool
    n_points: np.ndarray  # (N,) colliding head points per waypoint (whole sunk clusters where one is below z = 0)
    platform: np.ndarray  # (N,) some point below the platform
    foreign_above: np.ndarray  # (N,) hits material of an earlier region lying above the waypoint's layer
    near_wp: np.ndarray  # (K,) waypoint of each near (not culled) head cluster
    near_cluster: np.ndarray  # (K,) cluster index
    near_colliding: np.ndarray  # (K,) bool: that cluster collides

    @property
    def n_colliding(self) -> int:
        return int(self.collides.sum())


def exact_check(P: torch.Tensor, Q: torch.Tensor, Tp: torch.Tensor, lp: torch.Tensor, gp: torch.Tensor,
                grid: FieldGrid, seq: Sequence, head: HeadClusters, chunk: int = 2048,
                above_slack_g: float = 0.0, progress=None) -> CheckResult:
    """Check every head point of every waypoint. P (N, 3) mm, Q (N, 4) quaternions, Tp (N,) float64 (for
    the cull), lp/gp (N,) label and guidance value of each waypoint."""
    N = len(P)
    centers = torch.as_tensor(head.center, dtype=torch.float32)
    radius = torch.as_tensor(head.radius, dtype=torch.float32)
    pts = torch.as_tensor(head.points, dtype=torch.float32)
    valid = torch.as_tensor(head.valid)
    cnt_c = valid.sum(1)  # real points per cluster
    lo = torch.as_tensor(grid.origin, dtype=torch.float32)
    hi = torch.as_tensor(grid.upper, dtype=torch.float32)
    collides = np.zeros(N, dtype=bool)
    npts = np.zeros(N, dtype=np.int64)
    plat = np.zeros(N, dtype=bool)
    foreign = np.zeros(N, dtype=bool)
    near_w, near_c, near_col = [], [], []
    s_center = torch.as_tensor(head.super_center, dtype=torch.float32)
    s_radius = torch.as_tensor(head.super_radius, dtype=torch.float32)
    super_of = torch.as_tensor(head.super_of, dtype=torch.int64)
    with torch.no_grad():
        for s in range(0, N, chunk):
            e = min(N, s + chunk)
            n = e - s
            R = quat_to_matrix(Q[s:e].float())
            p = P[s:e].float()
            Tps = Tp[s:e]
            # level 0: super-clusters (a few dozen per head) -- material with T < T(p) within reach, or
            # the platform; only their clusters are looked at
            Cs = torch.einsum("nij,kj->nki", R, s_center) + p[:, None]  # (n, S, 3)
            off = torch.clamp(torch.maximum(lo - Cs, Cs - hi), min=0)
            s_mat = ((off * off).sum(-1) < s_radius[None] ** 2) & (seq.min_T_near_super(Cs) < Tps[:, None])
            s_near = s_mat | (Cs[..., 2] - s_radius[None] < 0)
            wi, ci = torch.nonzero(s_near[:, super_of], as_tuple=True)  # candidate (waypoint, cluster) pairs
            if len(wi) == 0:
                continue
            # level 1: the candidate clusters' spheres
            C = torch.einsum("mij,mj->mi", R[wi], centers[ci]) + p[wi]  # (M, 3)
            rc = radius[ci]
            off = torch.clamp(torch.maximum(lo - C, C - hi), min=0)
            mat_near = ((off * off).sum(-1) < rc ** 2) & (seq.min_T_near(C) < Tps[wi])
            plat_near = C[:, 2] - rc < 0
            keep = mat_near | plat_near
            wi, ci, C, rc, mat_near = wi[keep], ci[keep], C[keep], rc[keep], mat_near[keep]
            # a cluster wholly below the platform decides its waypoint: the rest need no point checks
            sunk = C[:, 2] + rc < 0
            w_sunk = torch.zeros(n, dtype=torch.bool)
            if bool(sunk.any()):
                w_sunk[wi[sunk]] = True
                ws = w_sunk.numpy()
                collides[s:e] |= ws
                plat[s:e] |= ws
                npts[s:e] += torch.zeros(n, dtype=torch.int64).index_add_(0, wi[sunk], cnt_c[ci[sunk]]).numpy()
                ps = w_sunk[wi]
                near_w.append((wi[ps] + s).numpy())
                near_c.append(ci[ps].numpy())
                near_col.append(sunk[ps].numpy())
                live = ~ps
                wi, ci, mat_near = wi[live], ci[live], mat_near[live]
            if len(wi) == 0:
                continue
            # the near pairs' head points: one batched transform per pair (padded to the largest cluster)
            Rw = R[wi]
            Xp = torch.baddbmm(p[wi][:, None, :], pts[ci], Rw.transpose(1, 2))  # (npair, P, 3) part frame
            vp = valid[ci]  # (npair, P)
            below_p = (Xp[..., 2] < 0) & vp
            hit_p = below_p.clone()
            fa_p = torch.zeros_like(below_p)
            mp = torch.nonzero(mat_near, as_tuple=True)[0]
            if len(mp):
                # material: cheap conservative bound first (on the padded layout, padding masked), the
                # full predicate only where it may hold
                Xm = Xp.index_select(0, mp)
                tb = seq.T_bound(Xm)  # (nm, P)
                wm = wi.index_select(0, mp)
                cand_m = (tb < Tps.index_select(0, wm)[:, None] + 1e-9) & vp.index_select(0, mp)
                pl_, sl = torch.nonzero(cand_m, as_tuple=True)
                if len(pl_):
                    wc = wm[pl_]
                    lpw = lp[s:e][wc]
                    gpw = gp[s:e][wc]
                    prc, phi, g, gg, lx = printed_mask(Xm[pl_, sl], lpw, gpw, grid, seq)
                    pa = mp[pl_]
                    hit_p[pa, sl] |= prc
                    fa_p[pa, sl] = prc & (lx != lpw) & (g > gpw + above_slack_g)
            hit_cnt = hit_p.sum(1)  # per pair
            cnt_w = torch.zeros(n, dtype=torch.int64).index_add_(0, wi, hit_cnt)
            npts[s:e] += cnt_w.numpy()
            collides[s:e] |= cnt_w.numpy() > 0
            pb = torch.zeros(n, dtype=torch.int64).index_add_(0, wi, below_p.sum(1))
            plat[s:e] |= pb.numpy() > 0
            fb = torch.zeros(n, dtype=torch.int64).index_add_(0, wi, fa_p.sum(1))
            foreign[s:e] |= fb.numpy() > 0
            hit_pair = hit_cnt > 0
            near_w.append((wi + s).numpy())
            near_c.append(ci.numpy())
            near_col.append(hit_pair.numpy())
            if progress is not None:
                progress.check()

    def cat(a, dt):
        return np.concatenate(a) if a else np.zeros(0, dtype=dt)

    return CheckResult(collides, npts, plat, foreign, cat(near_w, np.int64), cat(near_c, np.int64),
                       cat(near_col, bool))

"""SDF φ of the part (paper §4.1): training data and the training loop.

Mesh inputs: surface samples with face normals, plus off-surface samples whose exact signed distance comes
from libigl with a fast-winding-number sign (so open meshes such as the Stanford bunny work); the paper's
gradient terms (normal alignment, eikonal, Laplacian) join that supervision where their weights are non-zero
(the default mesh recipe fits the values only: one backward pass per step).
Point clouds: the paper's unsupervised losses (surface, normal, off-surface exp(-γ|φ|), eikonal, Laplacian), or
(``supervised``) approximate signed distances from the oriented points (:func:`point_cloud_signed_distance`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.part import Part
from ..progress import Progress
from . import diffops
from .config import SDFConfig
from .siren import ScalarField, Siren


def exact_signed_distance(mesh_v: np.ndarray, mesh_f: np.ndarray, q: np.ndarray, chunk: int = 200_000) -> np.ndarray:
    """Signed distance (negative inside) from query points to a possibly open mesh (winding-number sign)."""
    import igl

    v = np.ascontiguousarray(mesh_v, dtype=np.float64)
    f = np.ascontiguousarray(mesh_f, dtype=np.int64)
    out = np.empty(len(q))
    for i in range(0, len(q), chunk):
        s, *_ = igl.signed_distance(np.ascontiguousarray(q[i:i + chunk], dtype=np.float64), v, f,
                                    sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
        out[i:i + chunk] = s
    return out


def point_cloud_signed_distance(points: np.ndarray, normals: np.ndarray, q: np.ndarray, k: int = 8) -> np.ndarray:
    """Approximate signed distance (negative inside) from query points to the surface an oriented point cloud
    samples. Magnitude: with p the nearest point, n its normal, r = q - p and h the local point spacing,
    sqrt(max(|r_t| - h, 0)^2 + (r.n)^2) (r_t: the tangential part of r), i.e. the distance to the tangent disc of
    radius h at p: the distance to the tangent plane near the surface, to the point far away. Sign: the fast
    winding number of the oriented points (Barill et al. 2018), inside where its magnitude exceeds 1/2."""
    import igl
    from scipy.spatial import cKDTree

    P = np.ascontiguousarray(points, dtype=np.float64)
    N = np.ascontiguousarray(normals, dtype=np.float64)
    tree = cKDTree(P)
    dk, _ = tree.query(P, k=k + 1, workers=-1)
    area = np.pi * dk[:, -1] ** 2 / k  # a disc through the k-th neighbour holds about k points
    h = np.sqrt(area / np.pi)  # radius of each point's share of the surface
    Q = np.ascontiguousarray(q, dtype=np.float64)
    _, j = tree.query(Q, k=1, workers=-1)
    r = Q - P[j]
    rn = np.einsum("ij,ij->i", r, N[j])
    rt = np.linalg.norm(r - rn[:, None] * N[j], axis=1)
    d = np.sqrt(np.maximum(rt - h[j], 0.0) ** 2 + rn ** 2)
    # first-order expansion, cheaper than the second order: its small error can flip the sign only where |w| is
    # near 1/2, i.e. at the surface (where the distance is ~0) or at a scan's holes (where either sign is a guess)
    w = igl.fast_winding_number(P, N, area, Q, expansion_order=1)
    return np.where(np.abs(w) > 0.5, -d, d)  # |w|: consistently inward normals give w = -1 inside


@dataclass
class SDFData:
    """Fixed pools of training samples (normalised coordinates), mini-batched during training."""

    surf_p: torch.Tensor
    surf_n: torch.Tensor
    space_p: torch.Tensor
    space_d: torch.Tensor | None  # exact signed distances (supervised) or None

    @classmethod
    def build(cls, part: Part, cfg: SDFConfig, rng: np.random.Generator, device) -> SDFData:
        sp, sn = part.sample_surface(cfg.pool_surface, rng)
        n_uniform = int(round(cfg.pool_space * cfg.uniform_fraction))
        n_near = cfg.pool_space - n_uniform
        base, _ = part.sample_surface(n_near, rng)
        sig = np.asarray(cfg.near_sigma)[rng.integers(0, len(cfg.near_sigma), size=n_near)]
        near = base + rng.normal(size=base.shape) * sig[:, None]
        uni = rng.uniform(-1, 1, size=(n_uniform, 3))
        space = np.clip(np.concatenate([near, uni]), -1, 1)
        d = None
        if part.is_mesh and cfg.supervised:
            d = exact_signed_distance(part.vertices_n(), part.faces, space)
        elif cfg.supervised:  # a scan: distances to its tangent discs, winding-number sign
            d = point_cloud_signed_distance(part.transform.to_normalized(part.points_mm), part.normals, space)
        else:
            # unsupervised: keep off-surface points that are not too close to the scan (reference: > 0.02)
            from scipy.spatial import cKDTree

            dist, _ = cKDTree(sp).query(space, k=1)
            space = space[dist > 0.02]
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
        return cls(t(sp), t(sn), t(space), None if d is None else t(d))


def sdf_loss(field: ScalarField, data: SDFData, cfg: SDFConfig, frac: float, gen: torch.Generator):
    """One step's loss terms as a dict of named, weighted terms (their sum is the loss)."""
    dev = data.surf_p.device
    i_s = torch.randint(0, len(data.surf_p), (cfg.surface_batch,), device=dev, generator=gen)
    i_o = torch.randint(0, len(data.space_p), (cfg.space_batch,), device=dev, generator=gen)
    grad_terms = cfg.w_normal > 0 or cfg.w_eikonal > 0
    xs, xo = data.surf_p[i_s], data.space_p[i_o]
    x = torch.cat([xs, xo])
    if grad_terms:  # ∇φ as part of the graph (analytic for a SIREN)
        y, g = field.value_and_grad(x, create_graph=True)
        gs = g[: len(xs)]
    else:
        y = field(x)
    ys, yo = y[: len(xs)], y[len(xs):]
    terms = {"surface": cfg.w_dist * ys.abs().mean()}
    if grad_terms:
        if cfg.w_normal > 0:
            terms["normal"] = cfg.w_normal * (1 - torch.nn.functional.cosine_similarity(
                gs, data.surf_n[i_s], dim=-1)).mean()
        if cfg.w_eikonal > 0:
            terms["eikonal"] = cfg.w_eikonal * (g.norm(dim=-1) - 1).abs().mean()
    if data.space_d is not None:
        terms["supervised"] = cfg.w_supervised * (yo - data.space_d[i_o]).abs().mean()
    else:
        terms["offsurface"] = cfg.w_offsurface * torch.exp(-cfg.gamma * yo.abs()).mean()
    if cfg.w_laplacian > 0 and frac < cfg.laplacian_until:
        m = min(cfg.laplacian_batch, len(i_o))
        xl = data.space_p[i_o[:m]].requires_grad_(True)
        lap = diffops.laplacian(field(xl), xl)
        terms["laplacian"] = cfg.w_laplacian * (1 - frac / cfg.laplacian_until) * (lap ** 2).mean()
    return terms


def train_sdf(part: Part, cfg: SDFConfig, device, seed: int = 0, progress: Progress | None = None):
    """Train φ. Returns ``(field, history)`` where history maps term name -> list of values per step."""
    progress = progress or Progress()
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    data = SDFData.build(part, cfg, rng, device)
    t_data = time.perf_counter() - t0
    field = ScalarField(Siren(cfg.net)).to(device)
    opt = torch.optim.Adam(field.parameters(), lr=cfg.lr, betas=(0.9, cfg.adam_beta2))
    gen = torch.Generator(device=device).manual_seed(seed)
    history: dict[str, list[float]] = {"total": []}
    progress.stage("sdf", cfg.steps)
    for step in range(cfg.steps):
        frac = step / max(1, cfg.steps)
        lr = cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * frac))
        if frac < cfg.lr_warmup:  # linear warm-up: a high rate on a fresh high-frequency SIREN leaves
            lr *= (step + 1) / (cfg.lr_warmup * cfg.steps + 1)  # spurious far-field surfaces
        for pg in opt.param_groups:
            pg["lr"] = lr
        terms = sdf_loss(field, data, cfg, frac, gen)
        loss = sum(terms.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(field.parameters(), 1.0)
        opt.step()
        history["total"].append(loss.item())
        for k, v in terms.items():
            history.setdefault(k, []).append(v.item())
        if step % 10 == 0 or step == cfg.steps - 1:
            progress.update(step + 1 - progress.done, loss=loss.item())
    progress.close_stage()
    field.eval()
    history["_data_s"] = [t_data]
    return field, history


def evaluate(field: ScalarField, x: np.ndarray, batch: int = 100_000, grad: bool = False):
    """φ (and optionally ∇φ) at normalised points, as numpy."""
    dev = next(iter(list(field.parameters()) + list(field.buffers())), torch.empty(0)).device  # analytic: CPU
    vals, grads = [], []
    for i in range(0, len(x), batch):
        xb = torch.as_tensor(x[i:i + batch], dtype=torch.float32, device=dev)
        if grad:
            v, g = field.value_and_grad(xb)
            grads.append(g.cpu().numpy())
        else:
            with torch.no_grad():
                v = field(xb)
        vals.append(v.detach().cpu().numpy())
    v = np.concatenate(vals).astype(np.float64)
    return (v, np.concatenate(grads).astype(np.float64)) if grad else v

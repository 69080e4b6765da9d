"""Guidance field g (paper §4.2): curvature warm-up, stage 1 on the surface, stage 2 in the interior.

* pre-training: g fitted to the height z (a monotone start, as the authors' code does);
* warm-up: ∇g aligned (sign-free) with the minimum principal curvature direction of the SDF's level set
  (weighted by the local anisotropy of the curvature, since the direction is arbitrary at umbilics),
  plus the base Neumann condition ∇g ∥ +z in the bottom band Ω_b;
* stage 1 (surface only): Dirichlet energy of the projected gradient v_T = P∇g along the surface,
  the relaxed support-free term σ(k_SF(|ĝ·n| - sin α)), the base condition, and a scale term that keeps
  the mean |v_T| at 1 (the energy is otherwise minimised by shrinking g);
* stage 2 (interior + surface): Dirichlet smoothness ∫_Ω |∇g|^2 and alignment 1 - <∇g, v_T^(1)> with the
  stage-1 tangent field on the surface, plus the base condition and (unlike the authors' code, which
  leaves support-free to the motion stage) the support-free term again, since the alignment term alone
  does not stop ∇g from gaining a normal component; and a weak length term (|∇g| - 1)^2 that keeps the layer
  thickness (∝ 1/|∇g|) within the extruder's range, as the authors' code does with its gradient-length term.
* stages 1 and 2 also carry an upward term relu(-ĝ·z)^2 (not in the paper, whose support-free condition is
  sign-free): where ∇g points down, material printed early hangs above material printed later;
* and the warm-up and both stages a growth term relu(-ĝ·∇̂d_b)^2 (not in the paper): d_b is the distance
  through the part from its base (:mod:`.growth`), so ∇g may not point back towards the base along the part
  -- without it the sign-free curvature warm-up can start layers as islands in mid-air (local minima of g
  off the base, unprintable without support).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..progress import Progress
from . import diffops
from .config import GuidanceConfig
from .siren import ScalarField, Siren

FD_DIRS = 4
"""Random tangent directions per surface point in the surface Dirichlet energy's stencil."""


@dataclass
class GuidanceData:
    """Fixed sample pools (normalised coordinates) and SDF-derived quantities on them."""

    surf: torch.Tensor  # (S, 3) surface points
    n: torch.Tensor  # (S, 3) unit normals ∇φ/|∇φ|
    dmin: torch.Tensor  # (S, 3) minimum principal curvature direction
    dconf: torch.Tensor  # (S,) confidence of dmin: anisotropy |k_max - k_min| / (|k_max| + |k_min|)
    interior: torch.Tensor  # (I, 3) points with φ < 0
    base: torch.Tensor  # (B, 3) points of Ω_b (surface and interior, z below the band height)
    grow_surf: torch.Tensor | None = None  # (S, 3) unit ∇d_b at the surface points (0: undefined), see .growth
    grow_int: torch.Tensor | None = None  # (I, 3) the same at the interior points
    fd_x: torch.Tensor | None = None  # (S, K, 3) points a step fd_eps along K random tangents of each surface point
    fd_n: torch.Tensor | None = None  # (S, K, 3) unit SDF normals there (the surface Dirichlet energy's stencil)

    @classmethod
    def build(cls, sdf: ScalarField, surface_pts: np.ndarray, interior_pts: np.ndarray, base_z_n: float,
              device, chunk: int = 20_000, grow_res: int = 0, fd_eps: float = 0.0, fd_dirs: int = FD_DIRS,
              seed: int = 0) -> GuidanceData:
        """``grow_res`` > 0: also the growth directions (:mod:`.growth`) on a grow_res^3 grid. ``fd_eps`` > 0:
        also the finite-difference stencil of :func:`surface_dirichlet_energy` (``fd_dirs`` random tangent
        directions per surface point, drawn with ``seed``), so that training does not evaluate the SDF."""
        ns, dms, confs = [], [], []
        for i in range(0, len(surface_pts), chunk):
            x = torch.as_tensor(surface_pts[i:i + chunk], dtype=torch.float32, device=device)
            _, g = sdf.value_and_grad(x)
            H = sdf.hessian(x)
            ns.append(diffops.normalize(g))
            kmin, kmax, dmin, _ = diffops.principal_directions(g, H)
            dms.append(dmin)
            confs.append((kmax - kmin).abs() / (kmax.abs() + kmin.abs()).clamp_min(1e-6))
        surf = torch.as_tensor(surface_pts, dtype=torch.float32, device=device)
        interior = torch.as_tensor(interior_pts, dtype=torch.float32, device=device)
        allp = torch.cat([surf, interior])
        base = allp[allp[:, 2] < base_z_n]
        if len(base) < 16:  # very thin band: take the lowest points
            base = allp[allp[:, 2].argsort()[:256]]
        gs = gi = None
        if grow_res > 0:
            from .growth import base_distance
            from .sdf import evaluate

            bd = base_distance(lambda x: evaluate(sdf, x), base_z_n, res=grow_res)
            gs = torch.as_tensor(bd.direction(surface_pts), dtype=torch.float32, device=device)
            gi = torch.as_tensor(bd.direction(interior_pts), dtype=torch.float32, device=device)
        n = torch.cat(ns)
        fx = fn = None
        if fd_eps > 0:
            fx, fn = fd_stencil(sdf, surf, n, fd_eps, fd_dirs, torch.Generator(device=device).manual_seed(seed),
                                chunk)
        return cls(surf, n, torch.cat(dms), torch.cat(confs).clamp(0, 1), interior, base, gs, gi, fx, fn)


def fd_stencil(sdf: ScalarField, x: torch.Tensor, n: torch.Tensor, eps: float, k: int, gen: torch.Generator,
               chunk: int = 20_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``x + eps t`` for ``k`` random unit tangents t of each point (``n``: unit normals) and the unit
    SDF normals there: (N, k, 3) each."""
    r = torch.randn((len(x), k, 3), device=x.device, dtype=x.dtype, generator=gen)
    nk = n[:, None, :].expand(-1, k, -1)
    x2 = (x[:, None, :] + eps * diffops.normalize(diffops.tangent_projection(r, nk))).reshape(-1, 3)
    n2 = torch.cat([diffops.normalize(sdf.value_and_grad(x2[j:j + chunk])[1]) for j in range(0, len(x2), chunk)])
    return x2.reshape(len(x), k, 3), n2.reshape(len(x), k, 3)


def _sample(n_total: int, batch: int, gen: torch.Generator, device) -> torch.Tensor:
    return torch.randint(0, n_total, (min(batch, n_total),), device=device, generator=gen)


def gradients(g_field: ScalarField, *xs: torch.Tensor) -> list[torch.Tensor]:
    """∇g at each of the point sets ``xs``, differentiable w.r.t. the weights, from one pass over all of them
    (cheaper than one per set; analytic for a SIREN: :meth:`.siren.Siren.value_and_input_grad`)."""
    _, g = g_field.value_and_grad(torch.cat(xs).detach(), create_graph=True)
    return list(g.split([len(a) for a in xs]))


def surface_dirichlet_energy(gr: torch.Tensor, g2: torch.Tensor, n: torch.Tensor, n2: torch.Tensor, eps: float):
    """Dirichlet energy |∇_S v_T|^2 of the projected gradient v_T = P∇g, by a finite difference along a random
    tangent direction t: |v_T(x + eps t) - v_T(x)|^2 / eps^2, times 2 (the mean over unit tangent directions of
    |D_t v|^2 is half the squared Frobenius norm on a 2-D tangent plane). ``gr``/``n``: ∇g and the unit normal
    at x; ``g2``/``n2`` the same at x + eps t (:func:`fd_stencil`). Needs only first derivatives of g, which is
    several times cheaper on the CPU than the Hessian. Returns (v_T, energy)."""
    v = gr - (gr * n).sum(-1, keepdim=True) * n
    v2 = g2 - (g2 * n2).sum(-1, keepdim=True) * n2
    return v, 2.0 * ((v2 - v) ** 2).sum(-1) / eps ** 2


def base_term(gr_base: torch.Tensor) -> torch.Tensor:
    """Neumann base condition: mean (1 - <ĝ, z>) over Ω_b, from ∇g at points of Ω_b."""
    return (1 - diffops.normalize(gr_base)[:, 2]).mean()


def upward_term(gr: torch.Tensor) -> torch.Tensor:
    """Per point relu(-ĝ·z)^2: zero while ∇g has a non-negative z component."""
    return torch.relu(-diffops.normalize(gr)[..., 2]) ** 2


def grow_term(gr: torch.Tensor, grow: torch.Tensor) -> torch.Tensor:
    """Per point relu(-ĝ·ĝ_b)^2: zero while ∇g does not point back towards the base through the part
    (``grow``: unit ∇d_b, zero where undefined)."""
    return torch.relu(-(diffops.normalize(gr) * grow).sum(-1)) ** 2


def support_free_sigmoid(d: torch.Tensor, n: torch.Tensor, sin_a: float, k: float) -> torch.Tensor:
    """Relaxed support-free term σ(k(|d̂·n| - sin α)) per point."""
    return torch.sigmoid(k * ((diffops.normalize(d) * n).sum(-1).abs() - sin_a))


def train_guidance(sdf: ScalarField, data: GuidanceData, cfg: GuidanceConfig, device, seed: int = 0,
                   progress: Progress | None = None):
    """Train g through the three phases. Returns ``(field, history)``."""
    progress = progress or Progress()
    torch.manual_seed(seed)
    gen = torch.Generator(device=device).manual_seed(seed + 1)
    g_field = ScalarField(Siren(cfg.net)).to(device)
    sin_a = math.sin(math.radians(cfg.support_free_angle_deg))
    history: dict[str, list[float]] = {}

    def run(name: str, steps: int, loss_fn, params_field: ScalarField):
        opt = torch.optim.Adam(params_field.parameters(), lr=cfg.lr)
        progress.stage(f"guidance:{name}", steps)
        for step in range(steps):
            terms = loss_fn()
            loss = sum(terms.values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params_field.parameters(), 1.0)
            opt.step()
            history.setdefault(f"{name}/total", []).append(loss.item())
            for k, v in terms.items():
                history.setdefault(f"{name}/{k}", []).append(v.item())
            if step % 10 == 0 or step == steps - 1:
                progress.update(step + 1 - progress.done, loss=loss.item())
        progress.close_stage()

    allp = torch.cat([data.surf, data.interior])
    use_grow = cfg.w_grow > 0 and data.grow_surf is not None

    def height_loss():
        i = _sample(len(allp), cfg.batch, gen, device)
        x = allp[i]
        y, gr = g_field.value_and_grad(x, create_graph=True)
        ez = torch.zeros_like(gr)
        ez[:, 2] = 1.0
        return {"value": ((y - x[:, 2]) ** 2).mean(), "gradient": ((gr - ez) ** 2).sum(-1).mean()}

    run("height", cfg.height_steps, height_loss, g_field)

    def warmup_loss():
        i = _sample(len(data.surf), cfg.batch, gen, device)
        xb = data.base[_sample(len(data.base), cfg.batch // 4, gen, device)]
        gr, gb = gradients(g_field, data.surf[i], xb)
        align = data.dconf[i] * (1 - (diffops.normalize(gr) * data.dmin[i]).sum(-1) ** 2)
        terms = {"base": cfg.w_base * base_term(gb), "curvature": cfg.w_curvature * align.mean()}
        if use_grow:
            terms["grow"] = cfg.w_grow * grow_term(gr, data.grow_surf[i]).mean()
        return terms

    run("warmup", cfg.warmup_steps, warmup_loss, g_field)

    def stage1_loss():
        i = _sample(len(data.surf), cfg.batch, gen, device)
        kk = torch.randint(0, data.fd_x.shape[1], (len(i),), device=device, generator=gen)
        xb = data.base[_sample(len(data.base), cfg.batch // 4, gen, device)]
        gr, g2, gb = gradients(g_field, data.surf[i], data.fd_x[i, kk], xb)
        v, energy = surface_dirichlet_energy(gr, g2, data.n[i], data.fd_n[i, kk], cfg.fd_eps)
        vnorm = v.norm(dim=-1)
        terms = {
            "smooth": cfg.w_smooth_surface * energy.mean(),
            "support_free": cfg.w_sf * support_free_sigmoid(gr, data.n[i], sin_a, cfg.k_sf).mean(),
            "scale": (vnorm.mean() - 1.0) ** 2,
        }
        if cfg.w_keep_curvature > 0:
            terms["curvature"] = cfg.w_keep_curvature * (
                data.dconf[i] * (1 - (diffops.normalize(gr) * data.dmin[i]).sum(-1) ** 2)).mean()
        terms["base"] = cfg.w_base * base_term(gb)
        if cfg.w_upward > 0:
            terms["upward"] = cfg.w_upward * upward_term(gr).mean()
        if use_grow:
            terms["grow"] = cfg.w_grow * grow_term(gr, data.grow_surf[i]).mean()
        return terms

    if cfg.stage1_steps > 0 and data.fd_x is None:  # data built without the stencil
        data.fd_x, data.fd_n = fd_stencil(sdf, data.surf, data.n, cfg.fd_eps, FD_DIRS,
                                          torch.Generator(device=device).manual_seed(seed + 2))
    run("stage1", cfg.stage1_steps, stage1_loss, g_field)

    # targets for stage 2: the stage-1 tangent field on the surface
    g1 = copy.deepcopy(g_field).eval()
    vt1 = []
    for j in range(0, len(data.surf), 20_000):
        _, gr = g1.value_and_grad(data.surf[j:j + 20_000])
        n = data.n[j:j + 20_000]
        vt1.append(gr - (gr * n).sum(-1, keepdim=True) * n)
    vt1 = torch.cat(vt1)

    def stage2_loss():
        i = _sample(len(data.surf), cfg.batch, gen, device)
        k = _sample(len(data.interior), cfg.batch, gen, device)
        xb = data.base[_sample(len(data.base), cfg.batch // 4, gen, device)]
        gs, gi, gb = gradients(g_field, data.surf[i], data.interior[k], xb)
        terms = {
            "smooth": cfg.w_smooth_interior * (gi ** 2).sum(-1).mean(),
            "align": cfg.w_align * (1 - (gs * vt1[i]).sum(-1)).mean(),
            "base": cfg.w_base * base_term(gb),
        }
        if cfg.w_length > 0:
            terms["length"] = cfg.w_length * 0.5 * (((gs.norm(dim=-1) - 1) ** 2).mean()
                                                    + ((gi.norm(dim=-1) - 1) ** 2).mean())
        if cfg.w_sf_stage2 > 0:
            terms["support_free"] = cfg.w_sf_stage2 * support_free_sigmoid(gs, data.n[i], sin_a, cfg.k_sf).mean()
        if cfg.w_upward > 0:
            terms["upward"] = cfg.w_upward * 0.5 * (upward_term(gs).mean() + upward_term(gi).mean())
        if use_grow:
            terms["grow"] = cfg.w_grow * 0.5 * (grow_term(gs, data.grow_surf[i]).mean()
                                                + grow_term(gi, data.grow_int[k]).mean())
        return terms

    run("stage2", cfg.stage2_steps, stage2_loss, g_field)
    g_field.eval()
    return g_field, history


def guidance_metrics(g_field: ScalarField, data: GuidanceData, cfg: GuidanceConfig) -> dict:
    """Support-free ratio of ∇g on the surface, singularity count, |∇g| range, g range."""
    sin_a = math.sin(math.radians(cfg.support_free_angle_deg))
    vs, vals = [], []
    for j in range(0, len(data.surf), 20_000):
        val, gr = g_field.value_and_grad(data.surf[j:j + 20_000])
        vs.append(gr)
        vals.append(val)
    gr = torch.cat(vs)
    n = data.n
    cosn = (diffops.normalize(gr) * n).sum(-1).abs()
    vt = (gr - (gr * n).sum(-1, keepdim=True) * n).norm(dim=-1)
    gi = torch.cat([g_field.value_and_grad(data.interior[j:j + 20_000])[1]
                    for j in range(0, len(data.interior), 20_000)])
    gnorm = torch.cat([gr.norm(dim=-1), gi.norm(dim=-1)])
    ival = torch.cat([g_field(data.interior[j:j + 20_000]).detach() for j in range(0, len(data.interior), 20_000)])
    allv = torch.cat([torch.cat(vals), ival])
    med = float(vt.median())
    p1, p99 = (float(torch.quantile(gnorm, q)) for q in (0.01, 0.99))
    gb = torch.cat([g_field.value_and_grad(data.base[j:j + 20_000])[1] for j in range(0, len(data.base), 20_000)])
    extra = {}
    if data.grow_surf is not None:  # ∇g pointing back towards the base through the part (see .growth)
        dots = torch.cat([(diffops.normalize(gr) * data.grow_surf).sum(-1),
                          (diffops.normalize(gi) * data.grow_int).sum(-1)])
        defined = torch.cat([data.grow_surf.norm(dim=-1), data.grow_int.norm(dim=-1)]) > 0
        extra["against_growth_fraction"] = float((dots[defined] < 0).float().mean()) if defined.any() else 0.0
    return {**extra,
        "support_free_ratio": float((cosn <= sin_a).float().mean()),
        "singular_points": int((vt < cfg.singularity_eps * med).sum()),
        "singular_fraction": float((vt < cfg.singularity_eps * med).float().mean()),
        "surface_points": int(len(vt)),
        "grad_norm_p1": p1,
        "grad_norm_p99": p99,
        "grad_norm_ratio_p99_p1": p99 / max(p1, 1e-12),
        "g_min": float(allv.min()),
        "g_max": float(allv.max()),
        "downward_fraction": float((torch.cat([gr, gi])[:, 2] < 0).float().mean()),
        "base_alignment_mean_cos": float(diffops.normalize(gb)[:, 2].mean()),
    }

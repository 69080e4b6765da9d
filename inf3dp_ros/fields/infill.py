"""Infill fields ψ_k (paper §4.3): density, support-free w.r.t. ∇g, reference direction, smoothness.

The reference direction of field k is d_int = cos β_k (ĝ × d_ref) + sin β_k (ĝ × (ĝ × d_ref)), always
perpendicular to ∇g; the patterns use β = {0°, 90°} (cross), {45°, -45°} (diamond), {0°, 60°, 120°} (hex).
"""

from __future__ import annotations

import math

import torch

from ..progress import Progress
from . import diffops
from .config import InfillConfig
from .siren import ScalarField, Siren


def reference_direction(ghat: torch.Tensor, d_ref: torch.Tensor, beta_rad: float) -> torch.Tensor:
    """d_int(β, d_ref, x) of the paper, normalised. ``ghat`` (N, 3) unit, ``d_ref`` (3,)."""
    a = torch.cross(ghat, d_ref.expand_as(ghat), dim=-1)
    b = torch.cross(ghat, a, dim=-1)
    d = math.cos(beta_rad) * a + math.sin(beta_rad) * b
    return diffops.normalize(d)


def density_target(cfg: InfillConfig, phi_interior: torch.Tensor) -> torch.Tensor:
    """ρ(x): constant, or denser where the local feature size (distance to the surface, -φ) is small."""
    if cfg.density == "constant":
        return torch.full_like(phi_interior, cfg.rho)
    lfs = (-phi_interior).clamp_min(0)
    return cfg.rho * (1 + cfg.feature_gain * (1 - lfs / lfs.max().clamp_min(1e-9)))


def train_infill(guidance: ScalarField, interior: torch.Tensor, phi_interior: torch.Tensor, cfg: InfillConfig,
                 device, seed: int = 0, progress: Progress | None = None, sin_alpha: float = math.sin(math.radians(40)),
                 k_sf: float = 30.0):
    """Train one field per β of the pattern. Returns ``(fields, histories, metrics)``."""
    progress = progress or Progress()
    betas = cfg.betas()
    ghat = torch.cat([diffops.normalize(guidance.value_and_grad(interior[j:j + 20_000])[1])
                      for j in range(0, len(interior), 20_000)])
    rho = density_target(cfg, phi_interior)
    d_ref = torch.as_tensor(cfg.d_ref, dtype=torch.float32, device=device)
    d_ref = d_ref / d_ref.norm()
    fields, histories, metrics = [], [], []
    for k, beta in enumerate(betas):
        torch.manual_seed(seed + 100 + k)
        gen = torch.Generator(device=device).manual_seed(seed + 200 + k)
        dint = reference_direction(ghat, d_ref, math.radians(beta))
        psi = ScalarField(Siren(cfg.net)).to(device)
        opt = torch.optim.Adam(psi.parameters(), lr=cfg.lr)
        hist: dict[str, list[float]] = {}
        progress.stage(f"infill:{k} (beta={beta:g} deg)", cfg.steps)
        for step in range(cfg.steps):
            i = torch.randint(0, len(interior), (min(cfg.batch, len(interior)),), device=device, generator=gen)
            _, gp = psi.value_and_grad(interior[i], create_graph=True)
            gpn = gp.norm(dim=-1)
            phat = gp / gpn[:, None].clamp_min(1e-9)
            terms = {
                "density": cfg.w_density * ((gpn - rho[i]) ** 2 / rho[i]).mean(),
                "support_free": cfg.w_sf * torch.sigmoid(k_sf * ((phat * ghat[i]).sum(-1).abs() - sin_alpha)).mean(),
                "reference": cfg.w_ref * (1 - (phat * dint[i]).sum(-1)).mean(),
            }
            if cfg.w_smooth > 0:  # the paper's Dirichlet energy ∫|∇ψ|^2 (Eq. 19)
                terms["smooth"] = cfg.w_smooth * (gpn ** 2).mean()
            loss = sum(terms.values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(psi.parameters(), 1.0)
            opt.step()
            hist.setdefault("total", []).append(loss.item())
            for name, v in terms.items():
                hist.setdefault(name, []).append(v.item())
            if step % 10 == 0 or step == cfg.steps - 1:
                progress.update(step + 1 - progress.done, loss=loss.item())
        progress.close_stage()
        psi.eval()
        gp = torch.cat([psi.value_and_grad(interior[j:j + 20_000])[1] for j in range(0, len(interior), 20_000)])
        cos_g = (diffops.normalize(gp) * ghat).sum(-1).abs()
        rel = (gp.norm(dim=-1) - rho).abs() / rho
        metrics.append({
            "beta_deg": beta,
            "support_free_ratio": float((cos_g <= sin_alpha).float().mean()),
            "density_rel_error_mean": float(rel.mean()),
            "reference_alignment_mean_cos": float((diffops.normalize(gp) * dint).sum(-1).mean()),
        })
        fields.append(psi)
        histories.append(hist)
    return fields, histories, metrics

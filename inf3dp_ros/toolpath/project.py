"""Batched projection of points onto the intersection of implicit surfaces (paper Eq. 13).

For every point ``x0`` solve ``min ½‖x - x0‖²  s.t.  f_i(x) = t_i`` (two constraints for a curve, three
for a curve's end on the clip surface) with the augmented-Lagrangian method: each iteration takes one
Gauss-Newton step on ``½‖x - x0‖² + λ·c + ρ/2 ‖c‖²`` — the 3×3 system ``(I + ρJᵀJ) dx = -(x - x0) - Jᵀ(λ + ρc)``
solved through the m×m Woodbury form ``(JJᵀ + I/ρ)`` (positive definite even where the constraint
gradients are parallel, e.g. at tangential contact) — then updates ``λ += ρ c``. All points of a batch
are solved at once in torch; converged points leave the active set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class ProjectionResult:
    x: np.ndarray  # (N, 3) projected points
    values: np.ndarray  # (N, m) field values at x
    grads: np.ndarray  # (N, m, 3) field gradients at the last linearisation point (within one step of x)
    residual: np.ndarray  # (N,) max_i |c_i| / ‖∇c_i‖ (first-order distance to the surfaces), normalised
    iterations: np.ndarray  # (N,) iterations used
    converged: np.ndarray  # (N,) bool


def _eval(fields, xt: torch.Tensor):
    vals, grads = [], []
    for f in fields:
        v, g = f.value_and_grad(xt)
        vals.append(v.reshape(-1))
        grads.append(g)
    return torch.stack(vals, dim=1), torch.stack(grads, dim=1)


def project(fields: list, targets: np.ndarray, x0: np.ndarray, *, dtype: torch.dtype, device: torch.device,
            tol: float = 1e-7, max_iter: int = 25, rho: float = 1e4, batch: int = 32768,
            progress=None, J0: np.ndarray | None = None) -> ProjectionResult:
    """Project ``x0`` (N, 3) onto ``{fields[i](x) = targets[:, i]}`` (``targets`` (N, m) or (m,)).

    ``J0`` (N, m, 3), optional: the constraint gradients near ``x0`` (e.g. interpolated from a projected
    polyline the points were resampled from). The first step then uses them and needs only field
    values; every later step re-evaluates the gradients, and convergence is always tested on exact
    values, so ``J0`` changes the cost, not the result's accuracy."""
    x0 = np.asarray(x0, dtype=np.float64)
    N, m = len(x0), len(fields)
    targets = np.array(np.broadcast_to(np.asarray(targets, dtype=np.float64), (N, m)), dtype=np.float64, copy=True)
    X = np.empty((N, 3))
    VAL = np.empty((N, m))
    GR = np.empty((N, m, 3))
    RES = np.empty(N)
    IT = np.zeros(N, dtype=np.int64)
    CONV = np.zeros(N, dtype=bool)
    eye = None
    for b0 in range(0, N, batch):
        sl = slice(b0, min(N, b0 + batch))
        x0t = torch.as_tensor(x0[sl], dtype=torch.float64, device=device)
        tt = torch.as_tensor(targets[sl], dtype=torch.float64, device=device)
        n = x0t.shape[0]
        x = x0t.clone()
        lam = torch.zeros(n, m, dtype=torch.float64, device=device)
        vals_out = torch.zeros(n, m, dtype=torch.float64, device=device)
        grads_out = torch.zeros(n, m, 3, dtype=torch.float64, device=device)
        res_out = torch.full((n,), float("inf"), dtype=torch.float64, device=device)
        it_out = torch.zeros(n, dtype=torch.int64, device=device)
        conv_out = torch.zeros(n, dtype=torch.bool, device=device)
        if eye is None or eye.shape[0] != m:
            eye = torch.eye(m, dtype=torch.float64, device=device)
        act = torch.arange(n, device=device)
        xa = x0t
        if J0 is not None:
            with torch.no_grad():
                v = torch.stack([f(xa.to(dtype)).reshape(-1) for f in fields], dim=1).double()
            J = torch.as_tensor(J0[sl], dtype=torch.float64, device=device)
        else:
            v, J = _eval(fields, xa.to(dtype))
            v, J = v.double(), J.double()
        for it in range(max_iter + 1):
            c = v - tt[act]
            gn = J.norm(dim=2).clamp_min(1e-12)
            res = (c.abs() / gn).amax(dim=1)
            res = torch.where(torch.isfinite(res), res, torch.full_like(res, float("inf")))
            vals_out[act], grads_out[act], res_out[act] = v, J, res
            it_out[act] = it
            x[act] = xa
            done = res < tol
            conv_out[act[done]] = True
            keep = ~done
            if it == max_iter or not bool(keep.any()):
                break
            act, xa, c, J, la, x0a = act[keep], xa[keep], c[keep], J[keep], lam[act[keep]], x0t[act[keep]]
            r = -(xa - x0a) - torch.einsum("nmk,nm->nk", J, la + rho * c)
            A = J @ J.transpose(1, 2) + eye / rho
            Jr = torch.einsum("nmk,nk->nm", J, r)
            y = torch.linalg.solve(A, Jr.unsqueeze(-1)).squeeze(-1)
            dx = r - torch.einsum("nmk,nm->nk", J, y)
            dx = torch.where(torch.isfinite(dx), dx, torch.zeros_like(dx))
            # limit the step (robustness far from the manifold / near singular points)
            step = dx.norm(dim=1, keepdim=True)
            dx = dx * torch.clamp(0.25 / step.clamp_min(1e-300), max=1.0)
            xa = xa + dx
            lam[act] = la + rho * (c + torch.einsum("nmk,nk->nm", J, dx))
            # cheap check first (values only, gradient norms of the last linearisation);
            # gradients are re-evaluated only where another step is needed
            with torch.no_grad():
                vq = torch.stack([f(xa.to(dtype)).reshape(-1) for f in fields], dim=1).double()
            rq = ((vq - tt[act]).abs() / gn[keep]).amax(dim=1)
            rq = torch.where(torch.isfinite(rq), rq, torch.full_like(rq, float("inf")))
            ok = rq < tol
            # stalled points (noise floor, non-smooth spots) stop after a few iterations
            stalled = (rq > 0.7 * res[keep]) & (it >= 3)
            if bool(ok.any()):
                ia = act[ok]
                x[ia], vals_out[ia], grads_out[ia], res_out[ia] = xa[ok], vq[ok], J[ok], rq[ok]
                it_out[ia] = it + 1
                conv_out[ia] = True
            nk = ~ok
            st = nk & stalled
            if bool(st.any()):
                ia = act[st]
                x[ia], vals_out[ia], grads_out[ia], res_out[ia] = xa[st], vq[st], J[st], rq[st]
                it_out[ia] = it + 1
                nk = nk & ~stalled
            if it + 1 == max_iter or not bool(nk.any()):
                if bool(nk.any()):
                    ia = act[nk]
                    x[ia], vals_out[ia], grads_out[ia], res_out[ia] = xa[nk], vq[nk], J[nk], rq[nk]
                    it_out[ia] = it + 1
                break
            act, xa = act[nk], xa[nk]
            v, J = _eval(fields, xa.to(dtype))
            v, J = v.double(), J.double()
            if progress is not None:
                progress.check()
        X[sl] = x.cpu().numpy()
        VAL[sl] = vals_out.cpu().numpy()
        GR[sl] = grads_out.cpu().numpy()
        RES[sl] = res_out.cpu().numpy()
        IT[sl] = it_out.cpu().numpy()
        CONV[sl] = conv_out.cpu().numpy()
        if progress is not None:
            progress.check()
    return ProjectionResult(X, VAL, GR, RES, IT, CONV)

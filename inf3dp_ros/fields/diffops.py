"""Differential operators on fields, by automatic differentiation (plain functions, tested against
analytic fields in ``tests/test_diffops.py``).

Conventions: ``x`` is an (N, D) tensor with ``requires_grad=True``; a scalar field value ``y`` is (N,)
or (N, 1); a vector field ``v`` is (N, K). ``create_graph=True`` keeps the result differentiable (for
losses). Unlike the authors' research code, the vector Laplacian is the Laplacian of *each* component.
"""

from __future__ import annotations

import torch


def gradient(y: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Gradient of a scalar field: (N, D)."""
    y = y.reshape(-1)
    (g,) = torch.autograd.grad(y, x, torch.ones_like(y), create_graph=create_graph, retain_graph=True)
    return g


def jacobian(v: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Jacobian of a vector field: (N, K, D) with J[n, k, d] = d v_k / d x_d."""
    rows = [gradient(v[:, k], x, create_graph) for k in range(v.shape[1])]
    return torch.stack(rows, dim=1)


def hessian(y: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Hessian of a scalar field: (N, D, D)."""
    g = gradient(y, x, create_graph=True)
    return jacobian(g, x, create_graph)


def divergence(v: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Divergence of a vector field (K == D): (N,)."""
    div = torch.zeros(v.shape[0], dtype=v.dtype, device=v.device)
    for d in range(v.shape[1]):
        div = div + gradient(v[:, d], x, create_graph)[:, d]
    return div


def laplacian(y: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Laplacian of a scalar field: (N,)."""
    return divergence(gradient(y, x, create_graph=True), x, create_graph)


def vector_laplacian(v: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """Component-wise Laplacian of a vector field: (N, K) with out[:, k] = Laplacian(v_k)."""
    return torch.stack([laplacian(v[:, k], x, create_graph) for k in range(v.shape[1])], dim=1)


def tangent_projection(v: torch.Tensor, n: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Project vectors ``v`` onto the plane orthogonal to ``n`` (n need not be unit): v - (v.n̂) n̂."""
    nh = n / n.norm(dim=-1, keepdim=True).clamp_min(eps)
    return v - (v * nh).sum(-1, keepdim=True) * nh


def normalize(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def principal_directions(grad: torch.Tensor, hess: torch.Tensor, eps: float = 1e-12):
    """Principal curvatures and directions of the level set through each point (Goldman 2005).

    Takes the gradient (N, 3) and Hessian (N, 3, 3) of an implicit function. Returns
    ``(k_min, k_max, d_min, d_max)``: curvatures (N,) and unit tangent directions (N, 3), where
    ``d_min`` belongs to the smaller curvature (signed, for the outward normal ∇f/|∇f|).
    """
    gn = grad.norm(dim=-1).clamp_min(eps)
    n = grad / gn[:, None]
    P = torch.eye(3, dtype=grad.dtype, device=grad.device)[None] - n[:, :, None] * n[:, None, :]
    # shape operator restricted to the tangent plane: S = -P H P / |grad| (symmetric)
    S = -(P @ hess @ P) / gn[:, None, None]
    S = 0.5 * (S + S.transpose(1, 2))
    evals, evecs = torch.linalg.eigh(S)  # ascending; one eigenvalue ~0 belongs to the normal
    # drop the eigenvector most aligned with the normal
    align = (evecs * n[:, :, None]).sum(1).abs()  # (N, 3)
    drop = align.argmax(dim=1)
    keep = torch.ones_like(align, dtype=torch.bool)
    keep[torch.arange(len(drop)), drop] = False
    kv = evals[keep].reshape(-1, 2)
    kd = evecs.transpose(1, 2)[keep].reshape(-1, 2, 3)
    # sign convention: curvature positive for a sphere with outward normal -> use -eigen of S? S = -PHP/|g|
    # For a sphere f=|x|-r, H = (I - nn^T)/r, S = -P/r: eigenvalues -1/r on the tangent plane.
    kv = -kv
    order = kv.argsort(dim=1)
    kv = torch.gather(kv, 1, order)
    kd = torch.gather(kd, 1, order[:, :, None].expand(-1, -1, 3))
    return kv[:, 0], kv[:, 1], kd[:, 0], kd[:, 1]

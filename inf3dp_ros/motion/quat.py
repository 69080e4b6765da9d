"""Quaternions (w, x, y, z) and tool frames, in torch (batched, differentiable)."""

from __future__ import annotations

import numpy as np
import torch

from ..rotations import rot_to_quat


def normalize(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) unit quaternions w, x, y, z -> (N, 3, 3) rotation matrices (tool frame -> part frame)."""
    q = normalize(q)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def quat_axes(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """LPD R(q)·z and self-rotation axis R(q)·x, each (N, 3)."""
    R = quat_to_matrix(q)
    return R[..., :, 2], R[..., :, 0]


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions w, x, y, z with w >= 0."""
    return rot_to_quat(R)


def frames_from_directions(d: np.ndarray, xref=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Rotation matrices (N, 3, 3) whose z column is ``d`` and whose x column is ``xref`` made orthogonal
    to ``d`` (world y where ``xref`` is nearly parallel to ``d``)."""
    d = np.asarray(d, dtype=np.float64)
    z = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    xr = np.broadcast_to(np.asarray(xref, dtype=np.float64), z.shape).copy()
    par = np.abs((xr * z).sum(1)) > 0.95
    xr[par] = (0.0, 1.0, 0.0)
    x = xr - (xr * z).sum(1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)

"""The quaternion motion field q(x): a SIREN 3 -> 4 (normalised output) on normalised coordinates.

Losses (paper §4.4, each returned as a named weighted term):

* warm-up: 1 - cos(R(q)·z, grad g) + 0.5 (1 - cos(R(q)·x, x_ref)), x_ref = world x made orthogonal;
* collision: mean penetration depth max(0, -phi_T(p, x)) in mm of the penetrating head points among the
  sampled (waypoint, cluster) pairs near printed material or the platform -- a mean, so its scale does not
  depend on batch or head sample counts; half the sampled pairs collided at the last exact check;
* support-free: mean over shell waypoints of sigmoid(k_SF (|R(q)·z · n| - sin alpha)), n = grad phi;
* smoothness: mean |d(R(q)·z)/dx|_F^2 and mean |d(R(q)·x)/dx|_F^2, separately, by autograd w.r.t. x.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..fields.siren import Siren, SirenConfig
from .config import MotionConfig
from .grid import FieldGrid
from .head import HeadClusters
from .quat import matrix_to_quat, normalize, quat_axes, quat_to_matrix
from .sequence import Sequence
from .tvsdf import CheckResult, tv_sdf


class QuatField(nn.Module):
    def __init__(self, width: int = 128, depth: int = 4, omega0: float = 8.0):
        super().__init__()
        self.net = Siren(SirenConfig(in_features=3, out_features=4, width=width, depth=depth, omega0=omega0,
                                     omega_hidden=30.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return normalize(self.net(x))


def jacobian_sq(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean squared Frobenius norm of dv/dx for v (B, 3) computed from x (B, 3) (create_graph)."""
    tot = 0.0
    for k in range(v.shape[1]):
        (gk,) = torch.autograd.grad(v[:, k].sum(), x, create_graph=True)
        tot = tot + (gk ** 2).sum(1)
    return tot.mean()


class MotionTrainer:
    """Trains q(x) on the waypoints. Positions in mm (part frame) and normalised (network input)."""

    def __init__(self, cfg: MotionConfig, P_mm: np.ndarray, P_n: np.ndarray, direction: np.ndarray,
                 shell: np.ndarray, normal: np.ndarray, grid: FieldGrid, head: HeadClusters, seed: int = 0):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.P = torch.as_tensor(P_mm, dtype=torch.float32)
        self.Pn = torch.as_tensor(P_n, dtype=torch.float32)
        self.d = torch.as_tensor(direction, dtype=torch.float32)
        self.shell_idx = torch.as_tensor(np.flatnonzero(shell))
        self.n = torch.as_tensor(normal, dtype=torch.float32)
        self.grid, self.head = grid, head
        self.model = QuatField(cfg.q_width, cfg.q_depth, cfg.q_omega0)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.q_lr)
        self.gen = torch.Generator().manual_seed(seed)
        from .quat import frames_from_directions

        self.xref = torch.as_tensor(frames_from_directions(direction)[:, :, 0], dtype=torch.float32)
        self.sin_a = float(np.sin(np.radians(cfg.sf_angle_deg)))
        self.hpts = torch.as_tensor(head.points, dtype=torch.float32)
        self.hvalid = torch.as_tensor(head.valid)
        self.seq: Sequence | None = None
        self.check: CheckResult | None = None

    def set_sequence(self, seq: Sequence, Tp, lp, gp):
        self.seq = seq
        self.Tp = torch.as_tensor(Tp, dtype=torch.float64)
        self.lp = torch.as_tensor(lp, dtype=torch.int64)
        self.gp = torch.as_tensor(gp, dtype=torch.float32)

    def _sample(self, n: int, high: int) -> torch.Tensor:
        return torch.randint(0, high, (min(n, high),), generator=self.gen)

    def _step(self, loss_terms: dict) -> dict:
        if not loss_terms:
            return {}
        loss = sum(loss_terms.values())
        self.opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
        self.opt.step()
        return {k: float(v.detach()) for k, v in loss_terms.items()}

    def warmup(self, steps: int, progress=None) -> dict:
        terms = {}
        lr0 = self.opt.param_groups[0]["lr"]
        for g_ in self.opt.param_groups:
            g_["lr"] = max(lr0, 1e-3)
        for _ in range(steps):
            sel = self._sample(self.cfg.batch_waypoints, len(self.P))
            z, x = quat_axes(self.model(self.Pn[sel]))
            terms = {"align_z": (1 - (z * self.d[sel]).sum(1)).mean(),
                     "align_x": 0.5 * (1 - (x * self.xref[sel]).sum(1)).mean()}
            terms = self._step(terms)
            if progress is not None:
                progress.update(1, **terms)
        for g_ in self.opt.param_groups:
            g_["lr"] = lr0
        return terms

    def collision_term(self) -> torch.Tensor:
        chk = self.check
        if chk is None or len(chk.near_wp) == 0:
            return torch.zeros(())
        nb = self.cfg.batch_pairs
        col = np.flatnonzero(chk.near_colliding)
        rng = np.random.default_rng(int(torch.randint(0, 2 ** 31 - 1, (1,), generator=self.gen)))
        picks = [rng.integers(0, len(chk.near_wp), nb // 2 if len(col) else nb)]
        if len(col):
            picks.append(col[rng.integers(0, len(col), nb - nb // 2)])
        pi = np.concatenate(picks)
        wi = torch.as_tensor(chk.near_wp[pi])
        ci = torch.as_tensor(chk.near_cluster[pi])
        R = quat_to_matrix(self.model(self.Pn[wi]))
        X = torch.einsum("mij,mpj->mpi", R, self.hpts[ci]) + self.P[wi][:, None]
        phiT = tv_sdf(X, self.lp[wi][:, None], self.gp[wi][:, None], self.grid, self.seq)
        pen = torch.relu(-phiT) * self.hvalid[ci]
        # mean depth of the penetrating points: independent of batch size and head sampling density,
        # and it does not fade as fewer points penetrate
        return pen.sum() / (pen > 0).sum().clamp_min(1)

    def train_steps(self, steps: int, progress=None) -> dict:
        cfg = self.cfg
        terms = {}
        for _ in range(steps):
            t = {}
            if cfg.w_coll > 0:
                t["collision"] = cfg.w_coll * self.collision_term()
            if cfg.w_sf > 0 and len(self.shell_idx):
                si = self.shell_idx[self._sample(cfg.batch_waypoints, len(self.shell_idx))]
                z, _ = quat_axes(self.model(self.Pn[si]))
                c = (z * self.n[si]).sum(1).abs()
                t["support_free"] = cfg.w_sf * torch.sigmoid(cfg.k_sf * (c - self.sin_a)).mean()
            if cfg.w_smooth_lpd > 0 or cfg.w_smooth_rot > 0 or cfg.w_align > 0:
                sel = self._sample(cfg.batch_smooth, len(self.P))
                xs = self.Pn[sel].clone().requires_grad_(True)
                z, x = quat_axes(self.model(xs))
                if cfg.w_smooth_lpd > 0:
                    t["smooth_lpd"] = cfg.w_smooth_lpd * jacobian_sq(z, xs)
                if cfg.w_smooth_rot > 0:
                    t["smooth_rot"] = cfg.w_smooth_rot * jacobian_sq(x, xs)
                if cfg.w_align > 0:
                    t["align"] = cfg.w_align * (1 - (z * self.d[sel]).sum(1)).mean()
            terms = self._step(t)
            if progress is not None:
                progress.check()
        return terms

    def predict(self, batch: int = 65536) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([self.model(self.Pn[i:i + batch]) for i in range(0, len(self.Pn), batch)])


def exact_frames(direction: np.ndarray) -> np.ndarray:
    """Quaternions whose LPD is exactly ``direction`` (x axis: world x made orthogonal)."""
    from .quat import frames_from_directions

    return matrix_to_quat(frames_from_directions(direction))

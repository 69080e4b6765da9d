"""PNG pictures of the motion stage (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _sub(n, k):
    return np.linspace(0, n - 1, min(n, k)).astype(int) if n else np.zeros(0, dtype=int)


def collision_curve(path: Path, history, n_waypoints: int) -> None:
    plt = _plt()
    h = np.asarray(history, dtype=float)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    x = np.arange(len(h))
    ax.plot(x, 100 * h[:, 3], "o-", ms=3)
    for i in np.flatnonzero(np.diff(h[:, 0]) != 0):
        ax.axvline(i + 0.5, color="gray", ls="--", lw=0.8)
    ax.set_xlabel("exact check (epoch; dashed: partition refined)")
    ax.set_ylabel("colliding waypoints (%)")
    ax.set_title(f"collision rate ({n_waypoints} waypoints, every one checked)")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def order_picture(path: Path, P: np.ndarray, order: np.ndarray, region: np.ndarray) -> None:
    plt = _plt()
    sel = _sub(len(order), 40000)
    pts = P[order][sel]
    fig = plt.figure(figsize=(11, 5))
    for j, (c, title, cmap) in enumerate([(sel / max(1, len(order) - 1), "print order", "viridis"),
                                           (region[sel], f"regions ({int(region.max()) + 1})", "tab20")]):
        ax = fig.add_subplot(1, 2, j + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=c, s=0.3, cmap=cmap)
        ax.set_title(title)
        ax.set_box_aspect(np.ptp(P, axis=0) + 1e-6)
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
        ax.set_zlabel("z mm")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def lpd_histograms(path: Path, d0, z, normal, shell, alpha_deg: float) -> None:
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    if shell.any():
        for v, lab in ((d0, "grad g"), (z, "final LPD")):
            a = np.degrees(np.arcsin(np.clip(np.abs((v[shell] * normal[shell]).sum(1)), 0, 1)))
            axs[0].hist(a, bins=90, range=(0, 90), alpha=0.6, label=lab)
        axs[0].axvline(alpha_deg, color="r", ls="--", label=f"alpha = {alpha_deg:g} deg")
        axs[0].set_xlabel("angle between LPD and the surface tangent plane (deg), shell")
        axs[0].legend()
    dev = np.degrees(np.arccos(np.clip((z * d0).sum(1), -1, 1)))
    axs[1].hist(dev, bins=90, range=(0, max(1.0, float(dev.max()))))
    axs[1].set_xlabel("final LPD vs grad g (deg), all waypoints")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def key_frames(path: Path, P, order, q, lab, gp, head_pts, collides, n_frames: int = 4) -> None:
    """The head over the part printed so far at a few waypoints (colliding ones first, if any)."""
    import torch

    from .quat import quat_to_matrix

    plt = _plt()
    N = len(order)
    col = np.flatnonzero(collides[order]) if collides is not None else np.zeros(0, dtype=int)
    picks = list(col[_sub(len(col), n_frames)]) if len(col) else []
    for f in np.linspace(0.2, 0.95, n_frames):
        if len(picks) >= n_frames:
            break
        picks.append(int(f * (N - 1)))
    fig = plt.figure(figsize=(4 * len(picks), 4.4))
    lo, hi = P.min(0), P.max(0)
    for j, k in enumerate(picks):
        i = order[k]
        done = order[:k]
        done = done[_sub(len(done), 15000)]
        R = quat_to_matrix(torch.as_tensor(q[i][None])).numpy()[0]
        H = head_pts @ R.T + P[i]
        H = H[_sub(len(H), 3000)]
        ax = fig.add_subplot(1, len(picks), j + 1, projection="3d")
        ax.scatter(P[done, 0], P[done, 1], P[done, 2], s=0.2, c="tab:blue")
        ax.scatter(H[:, 0], H[:, 1], H[:, 2], s=0.3, c="tab:red" if collides[i] else "0.4")
        ax.scatter(*P[i], s=20, c="k")
        ax.set_xlim(lo[0] - 40, hi[0] + 40)
        ax.set_ylim(lo[1] - 40, hi[1] + 40)
        ax.set_zlim(0, hi[2] + 80)
        ax.set_box_aspect((hi[0] - lo[0] + 80, hi[1] - lo[1] + 80, hi[2] + 80))
        ax.set_title(f"waypoint {k}/{N}" + (" (collides)" if collides[i] else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_pictures(root, inp, res, cfg) -> list[str]:
    root = Path(root)
    ex = res.extra
    P = np.asarray(inp.waypoints["position"], dtype=np.float64)
    files = []
    collision_curve(root / "motion_collisions.png", res.history, len(P))
    files.append("motion_collisions.png")
    order_picture(root / "motion_order.png", P, res.order, res.region)
    files.append("motion_order.png")
    import torch

    from .quat import quat_axes

    z, _ = quat_axes(torch.as_tensor(ex["q_unordered"]))
    lpd_histograms(root / "motion_lpd.png", ex["direction"], z.numpy(), ex["normal"], ex["shell"], cfg.sf_angle_deg)
    files.append("motion_lpd.png")
    collides = np.zeros(len(P), dtype=bool)
    collides[res.order] = res.collides
    key_frames(root / "motion_keyframes.png", P, res.order, ex["q_unordered"], ex["lab"], ex["Tp"],
               ex["head"].all_points(), collides)
    files.append("motion_keyframes.png")
    return files

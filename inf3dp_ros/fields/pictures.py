"""PNG pictures of the fields stage (matplotlib, Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def sdf_slices(path: Path, sdf_eval, transform, extent_mm: np.ndarray, res: int = 160) -> None:
    """φ (mm) on the vertical plane y = 0 and the horizontal plane at mid-height, zero level in black."""
    plt = _plt()
    lo, hi = extent_mm
    pad = 0.1 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    sections = [(0, 2, (1, 0.0), "y = 0"), (0, 1, (2, 0.5 * (lo[2] + hi[2])), "mid-height")]
    for ax, (a, b, fixed, name) in zip(axes, sections):
        u = np.linspace(lo[a], hi[a], res)
        v = np.linspace(lo[b], hi[b], res)
        U, V = np.meshgrid(u, v)
        P = np.zeros((U.size, 3))
        P[:, a], P[:, b] = U.ravel(), V.ravel()
        P[:, fixed[0]] = fixed[1]
        D = sdf_eval(P).reshape(U.shape)
        lim = float(np.abs(D).max())
        im = ax.pcolormesh(U, V, D, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="auto")
        ax.contour(U, V, D, levels=[0.0], colors="k", linewidths=1.2)
        ax.contour(U, V, D, levels=np.linspace(-lim, lim, 21), colors="k", linewidths=0.3, alpha=0.4)
        ax.set_aspect("equal")
        ax.set_title(f"SDF φ (mm), plane {name}")
        ax.set_xlabel("xyz"[a] + " (mm)")
        ax.set_ylabel("xyz"[b] + " (mm)")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def guidance_surface(path: Path, pts_mm: np.ndarray, g: np.ndarray, n_iso: int = 25) -> None:
    """Surface points coloured by g from three directions, with points near iso-values drawn black."""
    plt = _plt()
    levels = np.linspace(g.min(), g.max(), n_iso + 2)[1:-1]
    band = 0.04 * (levels[1] - levels[0]) if len(levels) > 1 else 0.0
    near = np.zeros(len(g), dtype=bool)
    for u in levels:
        near |= np.abs(g - u) < band
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    views = [((0, 2), 1, "front (x-z)"), ((1, 2), 0, "side (y-z)"), ((0, 1), 2, "top (x-y)")]
    for ax, ((a, b), depth, name) in zip(axes, views):
        order = np.argsort(pts_mm[:, depth] * (-1 if depth == 1 else 1))
        sc = ax.scatter(pts_mm[order, a], pts_mm[order, b], c=g[order], s=1.5, cmap="viridis", linewidths=0)
        o2 = order[near[order]]
        ax.scatter(pts_mm[o2, a], pts_mm[o2, b], c="k", s=0.6, linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"guidance g, {name}")
        ax.set_xlabel("xyz"[a] + " (mm)")
        ax.set_ylabel("xyz"[b] + " (mm)")
    fig.colorbar(sc, ax=axes, shrink=0.7, label="g")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def support_free_histogram(path: Path, angle_deg: np.ndarray, alpha_deg: float) -> None:
    """Histogram of the angle between ∇g and the surface normal; support-free where >= 90° - α."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(angle_deg, bins=90, range=(0, 90), color="tab:blue")
    ax.axvline(90 - alpha_deg, color="tab:red", ls="--", label=f"support-free limit ({90 - alpha_deg:g}°)")
    ratio = float(np.mean(angle_deg >= 90 - alpha_deg))
    ax.set_title(f"angle(∇g, surface normal): {100 * ratio:.2f}% support-free")
    ax.set_xlabel("angle between printing direction and normal (deg, folded to [0, 90])")
    ax.set_ylabel("surface samples")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def training_curves(path: Path, histories: dict[str, dict[str, list[float]]]) -> None:
    """One panel per training run, every named loss term on a log scale."""
    plt = _plt()
    runs = list(histories.items())
    cols = min(3, len(runs))
    rows = math.ceil(len(runs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.8 * rows), squeeze=False)
    for ax, (name, hist) in zip(axes.ravel(), runs):
        for term, vals in hist.items():
            if term.startswith("_") or not vals:
                continue
            v = np.abs(np.asarray(vals, dtype=float)) + 1e-12
            ax.semilogy(v, lw=0.8, label=term)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(runs):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

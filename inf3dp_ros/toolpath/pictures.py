"""PNG pictures of a toolpath: layers, bead height histogram, close-up of a singular region."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _segments(pos, travel, curve, keep):
    """Line segments between consecutive printed rows (no travel), restricted to ``keep`` rows."""
    a = np.arange(len(pos) - 1)
    ok = (~travel[1:]) & (curve[1:] == curve[:-1]) & keep[:-1] & keep[1:]
    a = a[ok]
    return np.stack([pos[a], pos[a + 1]], axis=1), a


def _save(fig, path: Path) -> None:
    import io

    from ..plan import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def write_pictures(tp, out_dir: Path, max_segments: int = 150_000) -> list[str]:
    """Writes ``toolpath_layers.png``, ``toolpath_height_hist.png``, ``toolpath_singular.png``;
    returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    out_dir = Path(out_dir)
    files = []
    pos, layer = tp.position, tp.layer
    N = len(pos)
    if N == 0:
        return files
    # 1. toolpath coloured by layer
    stride = max(1, int(np.ceil(N / max_segments)))
    keep = np.zeros(N, dtype=bool)
    keep[::stride] = stride == 1
    if stride > 1:  # whole layers, every stride-th layer (keeps curves intact)
        L = np.unique(layer)
        keep = np.isin(layer, L[::stride])
    seg, a = _segments(pos, tp.travel_before, tp.curve, keep)
    fig = plt.figure(figsize=(11, 5.5))
    for i, (elev, azim, title) in enumerate([(20, -60, "shell + infill"), (20, -60, "shell only")]):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        sel = np.ones(len(a), bool) if i == 0 else tp.kind[a] == 0
        lc = Line3DCollection(seg[sel], cmap="viridis", linewidths=0.4)
        lc.set_array(layer[a][sel].astype(float))
        ax.add_collection3d(lc)
        lo, hi = pos.min(0), pos.max(0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(max(0.0, c[2] - r), c[2] + r)
        ax.view_init(elev, azim)
        ax.set_title(f"{title}: {int(sel.sum()):,} segments" + (f" (every {stride}th layer)" if stride > 1 else ""))
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
        ax.set_zlabel("z mm")
    fig.colorbar(lc, ax=fig.axes, shrink=0.6, label="layer")
    _save(fig, out_dir / "toolpath_layers.png")
    plt.close(fig)
    files.append("toolpath_layers.png")

    # 2. bead height histogram
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for k, name in ((0, "shell"), (1, "infill")):
        h = tp.height[tp.kind == k]
        if len(h):
            ax.hist(h, bins=60, alpha=0.6, label=f"{name} ({len(h):,})")
    ax.set_xlabel("bead height Δu / ‖∇g‖ (mm)")
    ax.set_ylabel("waypoints")
    ax.set_title(f"bead height {tp.height.min():.3f} – {tp.height.max():.3f} mm")
    ax.legend()
    fig.tight_layout()
    _save(fig, out_dir / "toolpath_height_hist.png")
    plt.close(fig)
    files.append("toolpath_height_hist.png")

    # 3. close-up of a singular region (highest singular cluster; else the thinnest layer spot)
    if len(tp.singular_points):
        center = tp.singular_points[np.argmax(tp.singular_points[:, 2])]
        what = "singular point (layer tangent to the surface)"
    else:
        center = pos[np.argmin(tp.height)]
        what = "thinnest layer"
    sh = tp.kind == 0
    d = np.linalg.norm(pos - center, axis=1)
    radius = max(8.0 * float(np.median(tp.height)), 3.0 * float(np.median(tp.width)))
    near = sh & (d < radius)
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    if near.any():
        seg, a = _segments(pos, tp.travel_before, tp.curve, near)
        if len(a):
            lc = Line3DCollection(seg, cmap="plasma", linewidths=1.0)
            lc.set_array(tp.height[a])
            ax.add_collection3d(lc)
            fig.colorbar(lc, ax=ax, shrink=0.6, label="bead height mm")
        ax.scatter(*pos[near].T, s=2, c="k")
    ax.scatter(*center, s=40, c="r", marker="x")
    ax.set_xlim(center[0] - radius, center[0] + radius)
    ax.set_ylim(center[1] - radius, center[1] + radius)
    ax.set_zlim(center[2] - radius, center[2] + radius)
    ax.set_title(f"close-up: {what}\n{int(near.sum())} shell waypoints within {radius:.1f} mm")
    _save(fig, out_dir / "toolpath_singular.png")
    plt.close(fig)
    files.append("toolpath_singular.png")
    return files

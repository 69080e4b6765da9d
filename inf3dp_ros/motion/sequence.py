"""The partition field l(x, g(x)) and the print sequence T = g + l * S.

The learned part is a classifier of the partition's continuous chains: a ReLU MLP (x, y, z, g) -> W -> W -> C
(W = ``MotionConfig.seq_width``) trained with cross-entropy on the waypoints' chain labels (paper §5.3). At a
query point the arg-max is taken over the chains whose g-range holds g(x) (half a layer of slack), which
removes confusions across heights. Refinement cuts the chains into bands of g; the region is the (band, chain)
pair, numbered band-major, so l(x, g) = L[band(g), chain(x, g)]. S = g_max - g_min + margin, so regions never
interleave: region l is printed completely before l + 1. Comparisons of T are done lexicographically on (l,
g), which is exact for any number of regions. ``mode="height"`` is the worst case T = g (one region).

Waypoints always use their exact labels (the classifier's accuracy on them is reported); the field labels
the arbitrary head points of the collision check through a label grid of the material voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from torch import nn

from .grid import FieldGrid


class PartitionMLP(nn.Module):
    def __init__(self, n_classes: int, width: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                 nn.Linear(width, n_classes))
        self.register_buffer("mu", torch.zeros(4))
        self.register_buffer("sd", torch.ones(4))

    def forward(self, xg: torch.Tensor) -> torch.Tensor:
        return self.net((xg - self.mu) / self.sd)


def train_classifier(xg: np.ndarray, labels: np.ndarray, n_classes: int, width: int = 256, steps: int = 400,
                     lr: float = 1e-3, batch: int = 1024, seed: int = 0, progress=None) -> tuple[PartitionMLP, float]:
    """Fit the partition MLP to (x_n, g) -> label; returns it and its accuracy on all samples."""
    torch.manual_seed(seed)
    model = PartitionMLP(n_classes, width)
    X = torch.as_tensor(xg, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.int64)
    model.mu.copy_(X.mean(0))
    model.sd.copy_(X.std(0).clamp_min(1e-6))
    if n_classes == 1:
        return model, 1.0
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    probe = torch.randint(0, len(X), (min(8192, len(X)),), generator=gen)
    for it in range(steps):
        sel = torch.randint(0, len(X), (min(batch, len(X)),), generator=gen)
        loss = nn.functional.cross_entropy(model(X[sel]), y[sel])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 50 == 49:
            if progress is not None:
                progress.check()
            with torch.no_grad():
                if float((model(X[probe]).argmax(1) == y[probe]).float().mean()) >= 0.9995:
                    break  # early stop: the probe set is classified (the full accuracy is reported)
    with torch.no_grad():
        pred = torch.cat([model(X[i:i + 65536]).argmax(1) for i in range(0, len(X), 65536)])
    return model, float((pred == y).float().mean())


def masked_argmax(logits: torch.Tensor, g: torch.Tensor, gmin: torch.Tensor, gmax: torch.Tensor,
                  slack: float) -> torch.Tensor:
    """Arg-max over the classes whose g-range (grown by ``slack``) holds g; the nearest range if none."""
    allowed = (g[:, None] >= gmin[None] - slack) & (g[:, None] <= gmax[None] + slack)
    none = ~allowed.any(1)
    if none.any():
        dist = torch.clamp(gmin[None] - g[:, None], min=0) + torch.clamp(g[:, None] - gmax[None], min=0)
        allowed[none] = dist[none] <= dist[none].min(1, keepdim=True).values + 1e-12
    return torch.where(allowed, logits, torch.full_like(logits, -torch.inf)).argmax(1)


@dataclass
class ChainField:
    """The trained chain classifier and the chain label of every material voxel of the grid."""

    model: PartitionMLP
    n_chains: int
    accuracy: float
    chain_grid: np.ndarray  # (nx, ny, nz) int64, -1 where there is no material

    @classmethod
    def train(cls, grid: FieldGrid, transform, wp_pos_mm, wp_g, wp_chain, n_chains: int, slack_g: float,
              width: int = 256, steps: int = 400, lr: float = 1e-3, seed: int = 0, progress=None,
              snap_radius_mm: float = 0.0) -> ChainField:
        """Train the classifier and label the material voxels. Voxels within ``snap_radius_mm`` of a
        waypoint of their own layer (g within half a layer) take that waypoint's exact label where the
        classifier disagrees, so the check does not rely on a misclassified voxel next to the toolpath;
        ``voxel_agreement`` reports how often the classifier agreed."""
        xg = np.concatenate([transform.to_normalized(wp_pos_mm), np.asarray(wp_g)[:, None]], 1)
        model, acc = train_classifier(xg, wp_chain, n_chains, width=width, steps=steps, lr=lr, seed=seed,
                                      progress=progress)
        gmin = torch.as_tensor([wp_g[wp_chain == k].min() for k in range(n_chains)], dtype=torch.float32)
        gmax = torch.as_tensor([wp_g[wp_chain == k].max() for k in range(n_chains)], dtype=torch.float32)
        mat = grid.phi < 2.0 * grid.h  # material and a band around it
        idx = np.argwhere(mat)
        lab = np.full(grid.shape, -1, dtype=np.int64)
        if len(idx) and n_chains > 1:
            feats = np.concatenate([transform.to_normalized(grid.origin + idx * grid.h), grid.g[mat][:, None]], 1)
            out = np.empty(len(idx), dtype=np.int64)
            with torch.no_grad():
                for i in range(0, len(idx), 65536):
                    f = torch.as_tensor(feats[i:i + 65536], dtype=torch.float32)
                    out[i:i + 65536] = masked_argmax(model(f), f[:, 3], gmin, gmax, slack_g).numpy()
            agreement = 1.0
            if snap_radius_mm > 0:
                from scipy.spatial import cKDTree

                pts = grid.origin + idx * grid.h
                d, j = cKDTree(wp_pos_mm).query(pts, k=8, distance_upper_bound=snap_radius_mm)
                jj = np.minimum(j, len(wp_chain) - 1)
                gv = grid.g[mat]
                # only waypoints of the voxel's own layer (|g difference| within half a layer) count
                ok = np.isfinite(d) & (np.abs(np.asarray(wp_g)[jj] - gv[:, None]) <= slack_g)
                near = ok.any(1)
                first = ok.argmax(1)
                lab_wp = wp_chain[jj[np.arange(len(jj)), first]]
                agree = out[near] == lab_wp[near]
                agreement = float(agree.mean()) if near.any() else 1.0
                out[near] = lab_wp[near]
            lab[mat] = out
        elif len(idx):
            lab[mat] = 0
            agreement = 1.0
        else:
            agreement = 1.0
        cf = cls(model=model, n_chains=n_chains, accuracy=acc, chain_grid=lab)
        cf.voxel_agreement = agreement
        return cf


@dataclass
class Sequence:
    """T = g + l * S for waypoints (exact labels) and for arbitrary points (label grid)."""

    n_regions: int
    S: float
    region_gmax: np.ndarray  # (C,) top g of each region
    wp_label: np.ndarray  # (N,) exact region of every waypoint
    label_grid: np.ndarray  # (nx, ny, nz) int64, -1 where there is no material
    grid: FieldGrid
    accuracy: float  # chain classifier accuracy on the waypoints
    minT: np.ndarray  # (nx, ny, nz) float64: lower bound of T over material within cull_radius
    cull_radius_mm: float
    mode: str = "partition"
    minT_super: np.ndarray | None = None  # as minT, within super_radius_mm (head super-clusters)
    super_radius_mm: float = 0.0
    material_offset_mm: float = 0.0
    """Material is phi < this (mm): half the bead width covers the shell beads' outer half (at most 1.1 voxels,
    so the nearest voxel of such a point lies in the labelled band of 2 voxels around the part)."""

    def __post_init__(self):
        self._labels_t = torch.as_tensor(self.label_grid)
        self._minT_t = torch.as_tensor(self.minT, dtype=torch.float64)
        self._minT_super_t = None if self.minT_super is None else torch.as_tensor(self.minT_super, dtype=torch.float64)
        self._gtop_t = torch.as_tensor(self.region_gmax, dtype=torch.float32)

    def T(self, g, label):
        """T = g + l * S (float64 for numpy inputs)."""
        return g + label * self.S

    def gtop(self, label: torch.Tensor) -> torch.Tensor:
        """Top g of the regions ``label`` (label -1 gives region 0's)."""
        return self._gtop_t[label.clamp_min(0)]

    # The lookups below take points outside the grid to its border voxels: those are free space (the grid
    # has a margin around the part), so labels there are -1 and T bounds inf, as for outside points.

    def label_at(self, x: torch.Tensor) -> torch.Tensor:
        """Region label (nearest voxel) at points (..., 3) mm; -1 outside the material."""
        return self._labels_t.reshape(-1)[self.grid.clamped_flat_index(x)]

    def T_bound(self, x: torch.Tensor) -> torch.Tensor:
        """Lower bound (float64) of T at points x if they are material (inf where they cannot be): the
        nearest voxel is a corner of x's cell, and its 3x3x3 g minimum covers all corners."""
        return self._Tmat_t.reshape(-1)[self.grid.clamped_flat_index(x)]

    def min_T_near(self, x: torch.Tensor) -> torch.Tensor:
        """Lower bound (float64) of T over material within ``cull_radius_mm`` of points x (inf: none)."""
        return self._minT_t.reshape(-1)[self.grid.clamped_flat_index(x)]

    def min_T_near_super(self, x: torch.Tensor) -> torch.Tensor:
        """As :meth:`min_T_near` within ``super_radius_mm`` (-inf, i.e. never culled, without that grid)."""
        if self._minT_super_t is None:
            return torch.full(x.shape[:-1], -float("inf"), dtype=torch.float64)
        return self._minT_super_t.reshape(-1)[self.grid.clamped_flat_index(x)]


def build_sequence(grid: FieldGrid, chain_field: ChainField | None, wp_chain: np.ndarray, wp_layer: np.ndarray,
                   wp_g: np.ndarray, band_g: np.ndarray, cuts, cull_radius_mm: float, slack_g: float,
                   mode: str = "partition", super_radius_mm: float = 0.0,
                   material_offset_mm: float = 0.0) -> Sequence:
    """Regions from chains and g-bands. ``band_g``: g thresholds of the cuts; ``cuts``: the layer ranks."""
    wp_g = np.asarray(wp_g, dtype=np.float64)
    S = float(wp_g.max() - wp_g.min()) + 4.0 * slack_g + 1e-3
    mat_grid = grid.phi < 2.0 * grid.h
    if mode == "height" or chain_field is None:
        wp_label = np.zeros(len(wp_g), dtype=np.int64)
        labels = np.where(mat_grid, 0, -1).astype(np.int64)
        C, acc = 1, 1.0
    else:
        nC = chain_field.n_chains
        wp_band = np.searchsorted(np.asarray(sorted(cuts), dtype=np.int64), wp_layer, side="right")
        key = wp_band * nC + wp_chain
        uniq, wp_label = np.unique(key, return_inverse=True)
        wp_label = wp_label.reshape(-1)
        C = len(uniq)
        nb = len(band_g) + 1
        # (band, chain) -> region; a pair that has no waypoints takes the chain's nearest band's region
        table = np.full((nb, nC), -1, dtype=np.int64)
        table[uniq // nC, uniq % nC] = np.arange(C)
        for c in range(nC):
            have = np.flatnonzero(table[:, c] >= 0)
            if len(have) == 0:
                continue
            near = have[np.abs(np.arange(nb)[:, None] - have[None]).argmin(1)]
            table[:, c] = table[near, c]
        cg = chain_field.chain_grid
        bg = np.searchsorted(band_g, grid.g, side="right")
        labels = np.where(cg >= 0, table[bg, np.maximum(cg, 0)], -1)
        acc = chain_field.accuracy
    # the grid's outermost voxels never count as material (lookups take outside points to them)
    labels[[0, -1], :, :] = -1
    labels[:, [0, -1], :] = -1
    labels[:, :, [0, -1]] = -1
    region_gmax = np.array([wp_g[wp_label == k].max() for k in range(C)])
    h = grid.h
    # culling bound: T at a point is >= min over its cell's corners of g, plus l(nearest corner) * S
    gmin3 = ndimage.minimum_filter(grid.g, size=3, mode="nearest")
    Tmat = np.where(labels >= 0, gmin3 + labels.astype(np.float64) * S, np.inf)
    r = int(np.ceil((cull_radius_mm + h) / h))
    minT = ndimage.minimum_filter(Tmat, size=2 * r + 1, mode="constant", cval=np.inf)
    minT_super = None
    if super_radius_mm > cull_radius_mm:
        rs = int(np.ceil((super_radius_mm + h) / h))
        minT_super = ndimage.minimum_filter(Tmat, size=2 * rs + 1, mode="constant", cval=np.inf)
    seq = Sequence(n_regions=C, S=S, region_gmax=region_gmax, wp_label=wp_label, label_grid=labels, grid=grid,
                    accuracy=acc, minT=minT, cull_radius_mm=cull_radius_mm, mode=mode, minT_super=minT_super,
                    super_radius_mm=float(super_radius_mm),
                    material_offset_mm=float(min(material_offset_mm, 1.1 * grid.h)))
    seq._Tmat_t = torch.as_tensor(Tmat, dtype=torch.float64)
    return seq

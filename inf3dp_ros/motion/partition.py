"""Partition for printing continuity (paper §4.4, after Zhong et al. 2023).

Nodes are the connected regions of each iso-layer of g (connected components of the layer's waypoints by
proximity); edges join regions of consecutive layers whose centres, or nearest waypoints, are closer than
``edge_factor`` x the mean layer height. The graph (a DAG from lower to upper layers) is decomposed into
continuous regions by a greedy climb: a region starts at the lowest node whose supporting nodes are all
printed and climbs to the nearest ready node of the next layer; it ends at a branch it cannot continue
(a merge whose other branch is not printed yet, or the top). At a split one branch continues the region, the
others start new ones, which is a Reeb-graph decomposition with the fewest arcs the greedy order allows.

Refinement adds *cut levels*: a cut at layer rank c starts a new band there, everything below c is printed
before anything from c up. With every layer cut the order is plain T = g (layer by layer).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


@dataclass
class PartitionGraph:
    layer_rank: np.ndarray  # (N,) rank of each waypoint's layer (by g), 0 = first printed
    node: np.ndarray  # (N,) node (layer region) of each waypoint
    node_layer: np.ndarray  # (M,) layer rank of each node
    node_center: np.ndarray  # (M, 3) mm
    node_g: np.ndarray  # (M,) median g of the node's waypoints
    preds: list[list[int]]  # node -> supporting nodes of the layer below
    succs: list[list[int]]
    layer_g: np.ndarray  # (L,) iso-value of each layer rank
    mean_layer_height_mm: float
    edge_threshold_mm: float
    connect_radius_mm: float = 0.0

    @property
    def n_nodes(self) -> int:
        return len(self.node_layer)

    @property
    def n_layers(self) -> int:
        return len(self.layer_g)

    @property
    def n_edges(self) -> int:
        return sum(len(s) for s in self.succs)


@dataclass
class Decomposition:
    """Regions in print order: ``node_region[m]`` is the region of node m; region r holds ``chains[r]``
    (its nodes bottom-up); ``cuts`` are the band starts used."""

    node_region: np.ndarray
    chains: list[list[int]]
    cuts: tuple[int, ...] = field(default_factory=tuple)

    @property
    def n_regions(self) -> int:
        return len(self.chains)


def build_graph(pos: np.ndarray, layer: np.ndarray, g: np.ndarray, height_mm: np.ndarray,
                width_mm: np.ndarray | None = None, edge_factor: float = 2.0,
                connect_radius_mm: float | None = None, support_window: int = 1) -> PartitionGraph:
    """Layer regions and their adjacency. ``layer`` ids need not be contiguous; layers are ranked by
    their median g. A waypoint with no waypoint of the next lower layer within reach is supported by the
    highest of the ``support_window`` layers below that has one (partial layers: 1 = the next layer only)."""
    pos = np.asarray(pos, dtype=np.float64)
    N = len(pos)
    ids, inv = np.unique(np.asarray(layer), return_inverse=True)
    inv = inv.reshape(-1)
    lg = np.array([np.median(g[inv == i]) for i in range(len(ids))])
    rank_of = np.empty(len(ids), dtype=np.int64)
    rank_of[np.argsort(lg, kind="stable")] = np.arange(len(ids))
    layer_rank = rank_of[inv]
    layer_g = np.sort(lg)
    h_mean = float(np.mean(height_mm)) if height_mm is not None and len(height_mm) else 1.0
    if connect_radius_mm is None:
        w = float(np.median(width_mm)) if width_mm is not None and len(width_mm) else h_mean
        # typical spacing of neighbouring waypoints within a layer
        tree = cKDTree(pos[:: max(1, N // 20000)])
        d, _ = tree.query(pos[:: max(1, N // 20000)], k=2)
        spacing = float(np.median(d[:, 1])) if len(d) > 1 else w
        gaps = float(np.percentile(d[:, 1], 95)) if len(d) > 1 else w
        connect_radius_mm = max(2.5 * spacing, 1.5 * gaps, 1.5 * w, 2.0 * h_mean)
    node = np.empty(N, dtype=np.int64)
    by_layer = [np.flatnonzero(layer_rank == r) for r in range(len(ids))]
    node_layer, centers, node_g = [], [], []
    m0 = 0
    for r, idx in enumerate(by_layer):
        P = pos[idx]
        if len(idx) == 1:
            lab, nc = np.zeros(1, dtype=np.int64), 1
        else:
            pairs = cKDTree(P).query_pairs(connect_radius_mm, output_type="ndarray")
            A = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
            nc, lab = connected_components(A, directed=False)
        node[idx] = m0 + lab
        for c in range(nc):
            sel = idx[lab == c]
            node_layer.append(r)
            centers.append(pos[sel].mean(0))
            node_g.append(float(np.median(g[sel])))
        m0 += nc
    node_layer = np.asarray(node_layer)
    centers = np.asarray(centers)
    M = m0
    thr = edge_factor * h_mean
    # nearest-waypoint test catches regions whose centres drift (sloped walls); half the in-layer
    # spacing is added so that sparse sampling along the curves does not break an edge
    thr_pts = max(thr, 0.5 * connect_radius_mm + h_mean)
    preds: list[set] = [set() for _ in range(M)]
    trees = [cKDTree(pos[idx]) if len(idx) else None for idx in by_layer]
    for r in range(len(ids) - 1):
        lo, up = by_layer[r], by_layer[r + 1]
        nodes_lo = np.unique(node[lo])
        nodes_up = np.unique(node[up])
        # centre distance
        dc = np.linalg.norm(centers[nodes_lo][:, None] - centers[nodes_up][None], axis=-1)
        for a, b in zip(*np.nonzero(dc < thr)):
            preds[nodes_up[b]].add(int(nodes_lo[a]))
        # nearest waypoints
        # local layer height: a waypoint's own height (distance to the layer below) where it is larger
        hup = np.asarray(height_mm)[up] if height_mm is not None else np.zeros(len(up))
        lim = np.maximum(thr_pts, edge_factor * hup)
        # the layer below a waypoint is the highest one with a waypoint within reach: the next rank, or, where
        # a partial layer is not printed (the toolpath's adaptive layers), a lower one (up to support_window)
        todo = np.arange(len(up))
        for r_lo in range(r, max(-1, r - support_window), -1):
            lo_r = by_layer[r_lo]
            if len(todo) == 0 or len(lo_r) == 0:
                continue
            d, j = trees[r_lo].query(pos[up[todo]], k=1, distance_upper_bound=float(lim[todo].max()))
            ok = np.isfinite(d) & (d < lim[todo])
            if ok.any():
                pr = np.unique(np.stack([node[lo_r][j[ok]], node[up[todo[ok]]]], 1), axis=0)
                for a, b in pr:
                    preds[int(b)].add(int(a))
            todo = todo[~ok]
    succs: list[list[int]] = [[] for _ in range(M)]
    for b in range(M):
        for a in preds[b]:
            succs[a].append(b)
    return PartitionGraph(layer_rank=layer_rank, node=node, node_layer=node_layer, node_center=centers,
                          node_g=np.asarray(node_g), preds=[sorted(p) for p in preds], succs=succs,
                          layer_g=layer_g, mean_layer_height_mm=h_mean, edge_threshold_mm=thr,
                          connect_radius_mm=float(connect_radius_mm))


def chains(graph: PartitionGraph) -> tuple[np.ndarray, list[list[int]]]:
    """Greedy continuous chains over the whole graph: (node -> chain, chains in print order)."""
    M = graph.n_nodes
    node_chain = np.full(M, -1, dtype=np.int64)
    waiting = np.array([len(graph.preds[v]) for v in range(M)])
    out: list[list[int]] = []
    C = graph.node_center
    heap = [(int(graph.node_layer[v]), int(v)) for v in range(M) if waiting[v] == 0]
    heapq.heapify(heap)
    left = M

    def assign(v, r):
        node_chain[v] = r
        for s in graph.succs[v]:
            waiting[s] -= 1
            if waiting[s] == 0:
                heapq.heappush(heap, (int(graph.node_layer[s]), int(s)))

    while left:
        while True:
            _, start = heapq.heappop(heap)
            if node_chain[start] < 0:
                break
        r = len(out)
        chain = [start]
        assign(start, r)
        cur = start
        while True:
            cand = [s for s in graph.succs[cur] if node_chain[s] < 0 and waiting[s] == 0]
            if not cand:
                break
            nxt = min(cand, key=lambda s: float(np.linalg.norm(C[s] - C[cur])))
            assign(nxt, r)
            chain.append(nxt)
            cur = nxt
        out.append(chain)
        left -= len(chain)
    return node_chain, out


def decompose(graph: PartitionGraph, cuts=(), base: tuple[np.ndarray, list] | None = None) -> Decomposition:
    """Regions = (band, chain) pairs in band-major, chain-minor order (``cuts``: layer ranks where a new
    band starts). Every chain is a topological order of its supports, so this order is printable; with no
    cuts the regions are the chains themselves."""
    cuts = tuple(sorted(set(int(c) for c in cuts if 0 < int(c) < graph.n_layers)))
    node_chain, ch = base if base is not None else chains(graph)
    band = np.searchsorted(np.asarray(cuts, dtype=np.int64), graph.node_layer, side="right")
    n_chain = len(ch)
    key = band * n_chain + node_chain
    uniq, node_region = np.unique(key, return_inverse=True)
    order_nodes = np.lexsort((graph.node_layer, node_region))
    regions = [[] for _ in range(len(uniq))]
    for v in order_nodes:
        regions[node_region[v]].append(int(v))
    return Decomposition(node_region=node_region.reshape(-1), chains=regions, cuts=cuts)


def band_thresholds(graph: PartitionGraph, cuts) -> np.ndarray:
    """g values separating the bands: midway between the layer below a cut and the cut layer."""
    lg = graph.layer_g
    return np.array([0.5 * (lg[c - 1] + lg[c]) for c in sorted(cuts)], dtype=np.float64)

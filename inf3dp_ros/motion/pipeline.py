"""The motion stage: partition -> sequence T -> quaternion field q, refined until no waypoint collides.

:func:`plan_motion` works on in-memory inputs (fields + waypoints; the tests use analytic fields);
:func:`run_motion` is the stage entry point on a plan directory (reads ``fields/`` and ``waypoints.npz``,
writes ``motion.npz``, pictures and the ``motion`` entry of ``plan.json``).

The loop (paper §4.4): warm up q on grad g; per refinement iteration train l on the current partition,
then train q epoch by epoch, each epoch ending with the exact check of every waypoint; stop at zero
colliding waypoints. Epochs stop after ``patience`` epochs without progress; the waypoints still colliding
(and the shell waypoints whose LPD is not support-free) are then repaired frame by frame with exact checks
and the frames around them smoothed under the same check (:mod:`.repair`), in rounds that widen the search
for the waypoints a round leaves colliding. If collisions remain, cut the partition right above the layers
of the waypoints that hit material of an earlier region lying above them (that material then prints after
them) and repeat, starting from the frames found so far. When no new cut helps or after
``max_refinements``, fall back to T = g (layer by layer); if that still collides, the colliding waypoints
are reported and marked in ``collides`` -- never hidden.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch

from ..errors import InputError, PlanError
from ..plan import PartTransform, Plan, atomic_savez
from ..progress import Progress
from .config import MotionConfig
from .grid import FieldGrid, eval_field_grad
from .head import HeadClusters, load_head_points
from .partition import Decomposition, band_thresholds, build_graph, chains, decompose
from .pathsmooth import smooth_along_path
from .qfield import MotionTrainer
from .quat import frames_from_directions, quat_axes
from .repair import _geodesic_deg, local_candidates, repair_orientations, smooth_frames, support_free_lpd
from .sequence import ChainField, Sequence, build_sequence
from .tvsdf import CheckResult, exact_check

REQUIRED = ("position", "direction", "kind", "layer")
PER_WAYPOINT = REQUIRED + ("normal", "curve", "width", "height", "travel_before", "g")


@dataclass
class MotionInputs:
    """Everything the motion stage needs, in memory."""

    sdf: Any  # ScalarField on normalised coords (normalised distance units)
    guidance: Any  # ScalarField on normalised coords
    transform: PartTransform
    waypoints: dict[str, np.ndarray]
    head_points_mm: np.ndarray | None = None  # tool frame; None: the shared head model
    head_source: str = ""
    support_window: int = 1  # layers below a waypoint searched for its support (partial layers: more than 1)
    layer_group: np.ndarray | None = None  # (N,) the partition's layer of each waypoint; None: its toolpath layer


@dataclass
class MotionResult:
    order: np.ndarray
    quaternion: np.ndarray  # (N, 4) in print order
    region: np.ndarray  # (N,) in print order
    collides: np.ndarray  # (N,) in print order
    metrics: dict
    timings: dict
    history: list = field(default_factory=list)  # per epoch: (iteration, epoch, colliding, rate)
    extra: dict = field(default_factory=dict)


def validate_waypoints(wp: dict) -> dict[str, np.ndarray]:
    missing = [k for k in REQUIRED if k not in wp]
    if missing:
        raise InputError(f"waypoints are missing {', '.join(missing)}")
    out = {k: np.asarray(v) for k, v in wp.items()}
    N = len(out["position"])
    if N == 0:
        raise InputError("there are no waypoints")
    for k, v in out.items():
        if k in PER_WAYPOINT and len(v) != N:
            raise InputError(f"waypoint array '{k}' has {len(v)} rows, position has {N}")
    for k in ("position", "direction"):
        if out[k].ndim != 2 or out[k].shape[1] != 3 or not np.isfinite(out[k]).all():
            raise InputError(f"waypoint array '{k}' must be finite (N, 3)")
    n = np.linalg.norm(out["direction"], axis=1)
    if (n < 1e-9).any():
        raise InputError(f"{int((n < 1e-9).sum())} waypoints have a zero printing direction")
    out["direction"] = out["direction"] / n[:, None]
    out.setdefault("height", np.ones(N))
    out.setdefault("width", np.ones(N))
    return out


def _angle_rate(order_pos, vec, jump_mm):
    """deg per mm of a unit vector field along consecutive (non-jump) moves of the print order."""
    d = np.linalg.norm(np.diff(order_pos, axis=0), axis=1)
    ok = (d > 1e-9) & (d < jump_mm)
    if not ok.any():
        return 0.0
    c = np.clip((vec[1:] * vec[:-1]).sum(1), -1, 1)
    ang = np.degrees(np.arccos(c))
    return float(ang[ok].sum() / d[ok].sum())


def _merge_check(full: CheckResult, sub: CheckResult, rows: np.ndarray) -> CheckResult:
    """``full`` with the waypoints ``rows`` replaced by ``sub``, their check (near pairs in waypoint order)."""
    out = {}
    for f in ("collides", "n_points", "platform", "foreign_above"):
        a = getattr(full, f).copy()
        a[rows] = getattr(sub, f)
        out[f] = a
    stale = np.zeros(len(full.collides), dtype=bool)
    stale[rows] = True
    keep = ~stale[full.near_wp]
    wp = np.concatenate([full.near_wp[keep], rows[sub.near_wp]])
    srt = np.argsort(wp, kind="stable")
    return CheckResult(out["collides"], out["n_points"], out["platform"], out["foreign_above"], wp[srt],
                       np.concatenate([full.near_cluster[keep], sub.near_cluster])[srt],
                       np.concatenate([full.near_colliding[keep], sub.near_colliding])[srt])


class MotionProblem:
    """The motion stage's state: :meth:`setup` (head, grid, partition, chain field, q trainer), then
    :meth:`solve` (the refinement loop). Tests use the parts separately."""

    def __init__(self, inp: MotionInputs, cfg: MotionConfig | None = None, progress: Progress | None = None):
        self.inp, self.cfg, self.progress = inp, cfg or MotionConfig(), progress or Progress()
        self.timings: dict[str, float] = {}
        self.history: list[tuple[int, int, int, float]] = []
        self.t0 = time.perf_counter()
        self.n_checks = 0
        self.repair_stats = {"candidates_checked": 0, "rounds": 0, "smooth_moves": 0, "smooth_checked": 0}

    def tic(self):
        """Start timing a phase; phases nest (the bead checks inside a repair count in both)."""
        self._ts = getattr(self, "_ts", [])
        self._ts.append(time.perf_counter())

    def toc(self, name):
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - self._ts.pop()

    def sequence_for(self, dec: Decomposition, mode: str) -> tuple[Sequence, np.ndarray]:
        """The sequence of a decomposition (``mode="height"``: T = g, one region)."""
        seq = build_sequence(self.grid, self.chain_field, self.wp_chain, self.graph.layer_rank, self.gp,
                             band_thresholds(self.graph, dec.cuts), dec.cuts,
                             cull_radius_mm=float(self.head.radius.max()), slack_g=self.slack_g, mode=mode,
                             super_radius_mm=float(self.head.super_radius.max()),
                             material_offset_mm=self.bead_offset_mm)
        return seq, seq.wp_label

    _bead: dict | None = None  # the robot stage's bead model, once the print order is final

    _last_check: dict | None = None  # the previous exact check: its sequence, frames and result

    def check(self, Q: torch.Tensor) -> CheckResult:
        """The exact check of every waypoint with frames ``Q``. A waypoint's verdict depends only on its own
        frame and the sequence, so under the sequence of the previous check only the waypoints whose frames
        changed are checked again (the repair rounds change a few); a new sequence checks them all."""
        self.tic()
        t, Qn = self.trainer, Q.detach().cpu().numpy()
        last = self._last_check
        changed = None
        if last is not None and last["seq"] is self.seq and last["Tp"] is t.Tp and last["Q"].shape == Qn.shape:
            changed = np.flatnonzero((Qn != last["Q"]).any(1))
            if len(changed) > 0.6 * self.N:
                changed = None
        if changed is None:
            r = exact_check(torch.as_tensor(self.P, dtype=torch.float32), Q, t.Tp, t.lp, t.gp, self.grid, self.seq,
                            self.head, chunk=self.cfg.check_chunk, above_slack_g=self.slack_g,
                            progress=self.progress)
        else:
            r = last["res"]
            if len(changed):
                rows_t = torch.as_tensor(changed)
                sub = exact_check(torch.as_tensor(self.P, dtype=torch.float32)[rows_t], Q[rows_t], t.Tp[rows_t],
                                  t.lp[rows_t], t.gp[rows_t], self.grid, self.seq, self.head,
                                  chunk=self.cfg.check_chunk, above_slack_g=self.slack_g, progress=self.progress)
                r = _merge_check(r, sub, changed)
        self._last_check = {"seq": self.seq, "Tp": t.Tp, "Q": Qn.copy(), "res": r}
        self.toc("exact_check")
        self.n_checks += 1
        if self._bead is not None:
            r = replace(r, collides=r.collides | self.bead_flags_all(Q.numpy().astype(np.float64)))
        return r

    def check_rows(self, rows: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Exact collision flags of waypoints ``rows`` (repeats allowed) with frames ``Q`` (numpy), for the
        candidate frames of the repair and the smoothing: a frame whose LPD is tilted more than
        ``MotionConfig.max_lpd_tilt_deg`` from the vertical counts as colliding too (the robot's arm)."""
        Q = np.asarray(Q, dtype=np.float64)
        out = np.zeros(len(Q), dtype=bool)
        if self.cfg.max_lpd_tilt_deg < 180.0:
            # z component of the tool's z axis R(q) e_z (quaternion w, x, y, z)
            zz = 1.0 - 2.0 * (Q[:, 1] ** 2 + Q[:, 2] ** 2) / np.maximum((Q ** 2).sum(1), 1e-300)
            out = zz < np.cos(np.radians(self.cfg.max_lpd_tilt_deg))
        todo = np.flatnonzero(~out)
        if len(todo) == 0:
            return out
        rows = np.asarray(rows, dtype=np.int64)[todo]
        Qt = Q[todo]
        rows_t = torch.as_tensor(rows)
        t = self.trainer
        r = exact_check(torch.as_tensor(self.P, dtype=torch.float32)[rows_t], torch.as_tensor(Qt, dtype=torch.float32),
                        t.Tp[rows_t], t.lp[rows_t], t.gp[rows_t], self.grid, self.seq, self.head,
                        chunk=self.cfg.check_chunk, above_slack_g=self.slack_g, progress=self.progress)
        col = r.collides.copy()
        if self._bead is not None:  # the bead model only where the exact check passes
            free = np.flatnonzero(~col)
            col[free] = self.bead_flags(rows[free], Qt[free])
        out[todo] = col
        return out

    # -- the robot stage's material model (beads) ------------------------------------------------------
    def bead_setup(self, order: np.ndarray) -> None:
        """Prepare :meth:`bead_flags` for the print ``order``."""
        from ..printer.arm import MOUNT_MM, get_robot
        from ..robot.clearance import ClearanceConfig

        wp = self.wp
        rank = np.empty(self.N, dtype=np.int64)
        rank[order] = np.arange(self.N)
        n = np.asarray(wp["direction"], dtype=np.float64)[order]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self._bead = {"rank": rank, "P": self.P[order], "n": n,
                      "w": np.asarray(wp["width"], dtype=np.float64)[order],
                      "h": np.asarray(wp["height"], dtype=np.float64)[order],
                      "spec": get_robot("ur5e"), "mount": MOUNT_MM,
                      # contact only (clearance < 0): a tiny reporting distance lets the check cull tightly
                      "cfg": ClearanceConfig(report_mm=0.01), "Q": None, "flags": None,
                      # a head given by the caller is the extruder; else the robot stage's own samples
                      "pts": None if self.inp.head_points_mm is None else np.asarray(self.inp.head_points_mm, float)}

    def bead_flags(self, rows: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """(M,) the extruder at waypoint ``rows[i]`` with frame ``Q[i]`` touches a bead printed before it (the
        robot stage's check, :func:`inf3dp_ros.robot.clearance.check_clearance`, extruder only)."""
        from ..robot.clearance import check_clearance
        from ..rotations import quat_to_rot

        b = self._bead
        M = len(rows)
        if M == 0:
            return np.zeros(0, dtype=bool)
        self.tic()
        k = b["rank"][rows]
        s = np.argsort(k, kind="stable")
        T = np.zeros((M, 4, 4))
        T[:, :3, :3] = quat_to_rot(Q[s] / np.linalg.norm(Q[s], axis=1, keepdims=True))
        T[:, :3, 3] = self.P[rows[s]]
        T[:, 3, 3] = 1.0
        cr = check_clearance(b["spec"], np.zeros((M, 6)), np.eye(4), b["P"], b["n"], b["w"], b["h"], b["cfg"],
                             extruder_pts_mm=b["pts"], k_of=k[s], only_bodies=("extruder",),
                             flange_part_mm=T @ b["mount"])
        out = np.zeros(M, dtype=bool)
        out[s] = cr.collides
        self.toc("bead_check")
        return out

    def bead_flags_all(self, Q: np.ndarray) -> np.ndarray:
        """:meth:`bead_flags` of every waypoint, re-checking only the frames changed since the last call."""
        b = self._bead
        if b["Q"] is None:
            changed = np.arange(self.N)
            b["flags"] = np.zeros(self.N, dtype=bool)
        else:
            changed = np.flatnonzero(np.abs(Q - b["Q"]).max(1) > 1e-9)
        b["flags"][changed] = self.bead_flags(changed, Q[changed])
        b["Q"] = Q.copy()
        return b["flags"].copy()

    def verify_beads(self, Q: torch.Tensor, best: dict, order: np.ndarray):
        """The final check against both material models and the repair of what either flags (see
        ``MotionConfig.verify_beads``); returns the frames, their check and statistics."""
        self.seq = best["seq"]
        self.trainer.set_sequence(best["seq"], best["Tp"], best["lab"], self.gp)
        self.bead_setup(order)
        self.progress.stage("motion: robot bead check", 1)
        chk = self.check(Q)
        before = int(self._bead["flags"].sum())
        self.progress.update(1, bead_contacts=before)
        if chk.n_colliding and self.cfg.repair_rounds > 0 and not self.out_of_time():
            Q, chk = self.repair(Q, chk, Q.numpy().astype(np.float64))
        after = int(self.bead_flags_all(Q.numpy().astype(np.float64)).sum())
        return Q, chk, {"bead_contacts_before": before, "bead_contacts_after": after}

    def support_free(self, Q: np.ndarray) -> np.ndarray:
        """(N,) the LPD of frames ``Q`` is support-free (always true at infill waypoints)."""
        z = quat_axes(torch.as_tensor(Q, dtype=torch.float64))[0].numpy()
        sin_a = float(np.sin(np.radians(self.cfg.sf_angle_deg)))
        return support_free_lpd(z, self.shell, self.normal, sin_a)

    def repair(self, Q: torch.Tensor, chk: CheckResult, base: np.ndarray) -> tuple[torch.Tensor, CheckResult]:
        """Repair the colliding waypoints (and the shell waypoints whose LPD is not support-free) frame by
        frame (see :mod:`.repair`), then smooth the frames around the repaired ones under the exact check.
        ``base``: the field's frames (the smoothing's anchor). Returns the new frames and their exact check."""
        cfg = self.cfg
        sin_a = float(np.sin(np.radians(cfg.sf_angle_deg)))
        Qn = Q.numpy().astype(np.float64)
        level = np.zeros(self.N, dtype=np.int64)  # search level of each waypoint: 0 standard, 1 wide, 2 dense
        sets = self.search_levels()
        normal_frames = frames_from_directions(self.wp["direction"])
        memo = self._fruitless_memo()
        for rnd in range(cfg.repair_rounds):
            bad = chk.collides.copy()
            if cfg.repair_support_free:
                bad |= ~self.support_free(Qn)
            rows = np.flatnonzero(bad)
            if len(rows) == 0 or self.out_of_time():
                break
            self.progress.stage(f"motion: repair (round {rnd + 1}, {int(chk.collides.sum())} colliding, "
                                f"{len(rows) - int(chk.collides.sum())} not support-free)", 1)
            self.tic()
            fixed_rows, checked, skipped_dense = [], 0, []
            for lv, (tilts, az, spins) in enumerate(sets):
                rs_all = rows[level[rows] == lv]
                # a search that found nothing finds nothing again around the same frame under the same check
                known = (memo[lv][rs_all] == Qn[rs_all]).all(1)
                if lv == 2:
                    skipped_dense.append(rs_all[known])
                rs_all = rs_all[~known]
                if lv == 2:
                    rs_all = rs_all[:cfg.repair_dense_max_rows]
                if len(rs_all) == 0:
                    continue
                K = len(local_candidates(tilts, az, spins)[0]) * (2 if lv == 2 else 1)
                per = max(1, 2_000_000 // K)  # rows per call: bounded candidate arrays
                for c0 in range(0, len(rs_all), per):
                    rs = rs_all[c0:c0 + per]
                    if checked >= cfg.repair_budget or self.out_of_time():
                        break
                    rr = repair_orientations(rs, Qn, self.check_rows, self.shell, self.normal, sin_a,
                                             tilts_deg=tilts, azimuths=az, spins_deg=spins,
                                             budget=cfg.repair_budget - checked, need_sf=~chk.collides[rs],
                                             centres=normal_frames[rs] if lv == 2 else None,
                                             stop=self.out_of_time, progress=self.progress)
                    checked += rr.candidates_checked
                    dry = rr.exhausted & ~rr.fixed
                    memo[lv][rs[dry]] = Qn[rs[dry]]
                    Qn[rs[rr.fixed]] = rr.quaternion[rr.fixed]
                    fixed_rows.append(rs[rr.fixed])
            self.toc("repair")
            fixed_rows = np.concatenate(fixed_rows) if fixed_rows else np.zeros(0, dtype=np.int64)
            self.repair_stats["candidates_checked"] += checked
            self.repair_stats["rounds"] += 1
            self.progress.update(1, fixed=len(fixed_rows), of=len(rows))
            if len(fixed_rows) and cfg.smooth_iterations > 0:
                self.progress.stage(f"motion: frame smoothing (round {rnd + 1})", cfg.smooth_iterations)
                self.tic()
                movable = None
                if self._bead is not None and cfg.bead_smooth_radius_mm > 0:
                    # the bead phase: the frames are final elsewhere, smooth only around the repaired ones
                    movable = np.zeros(self.N, dtype=bool)
                    near = self._tree().query_ball_point(self.P[fixed_rows], cfg.bead_smooth_radius_mm)
                    movable[np.concatenate([np.asarray(x, dtype=np.int64) for x in near])] = True
                sm = smooth_frames(Qn, self.P, base, fixed_rows, self.check_rows, self.shell, self.normal, sin_a,
                                   radius_mm=self.smooth_radius_mm, neighbours=cfg.smooth_neighbours,
                                   iterations=cfg.smooth_iterations, step=cfg.smooth_step,
                                   anchor=cfg.smooth_anchor, tol_deg=cfg.smooth_tol_deg, stop=self.out_of_time,
                                   progress=self.progress,
                                   movable=movable)
                self.toc("smooth")
                Qn = sm.quaternion
                self.repair_stats["smooth_moves"] += sm.moves_accepted
                self.repair_stats["smooth_checked"] += sm.candidates_checked
            was, searched_dense = chk.collides, np.zeros(self.N, dtype=bool)
            searched_dense[rows[level[rows] == len(sets) - 1]] = True
            searched_dense[np.concatenate(skipped_dense + [np.zeros(0, dtype=np.int64)])] = True
            chk = self.check(torch.as_tensor(Qn, dtype=torch.float32))
            # a waypoint left colliding by this round is searched with the next larger set next round
            up = chk.collides & was
            level[up] = np.minimum(level[up] + 1, len(sets) - 1)
            if len(fixed_rows) == 0 and not (chk.collides & ~searched_dense).any():
                break  # nothing found, and every waypoint left colliding had the dense search already
        return torch.as_tensor(Qn, dtype=torch.float32), chk

    def search_levels(self) -> tuple:
        """The repair's candidate sets (tilts, azimuths, spins): standard, wide, dense."""
        cfg = self.cfg
        return ((cfg.repair_tilts_deg, cfg.repair_azimuths, cfg.repair_spins_deg),
                (cfg.repair_wide_tilts_deg, cfg.repair_wide_azimuths, cfg.repair_wide_spins_deg),
                (cfg.repair_dense_tilts_deg, cfg.repair_dense_azimuths, cfg.repair_dense_spins_deg))

    futile_orders = 0  # print orders a probe showed could not do better (not trained)

    def probe_order(self, dec: Decomposition, mode: str, colliding: np.ndarray, Q: torch.Tensor,
                    best_n: int) -> tuple[bool, tuple | None]:
        """Whether the print order of ``dec`` may leave fewer than ``best_n`` waypoints colliding: under its
        sequence the waypoints ``colliding`` now (frames ``Q``) are checked and searched with every repair
        level; if as many as ``best_n`` of them still collide, a whole iteration (training, repair) in that
        order cannot do better. Returns (worth trying, the order's (sequence, labels) for reuse). Too many
        colliding waypoints, or no repair, are not probed (worth trying)."""
        cfg = self.cfg
        rows = np.flatnonzero(colliding)
        if cfg.repair_rounds == 0 or len(rows) == 0 or len(rows) > cfg.repair_dense_max_rows:
            return True, None
        self.progress.stage(f"motion: probe of the order {mode} ({len(rows)} colliding)", 1)
        self.tic()
        seq_lab = self.sequence_for(dec, mode)
        keep = (self.seq, self.trainer.Tp, self.trainer.lp)
        self.seq = seq_lab[0]
        self.trainer.set_sequence(seq_lab[0], seq_lab[0].T(self.gp, seq_lab[1]), seq_lab[1], self.gp)
        Qn = Q.numpy().astype(np.float64)
        left = rows[self.check_rows(rows, Qn[rows])]
        sin_a = float(np.sin(np.radians(cfg.sf_angle_deg)))
        sets = self.search_levels()
        for lv, (tilts, az, spins) in enumerate(sets):
            if len(left) < best_n or self.out_of_time():
                break
            centres = frames_from_directions(self.wp["direction"][left]) if lv == 2 else None
            rr = repair_orientations(left, Qn, self.check_rows, self.shell, self.normal, sin_a, tilts_deg=tilts,
                                     azimuths=az, spins_deg=spins, budget=cfg.repair_budget,
                                     need_sf=np.zeros(len(left), dtype=bool), centres=centres,
                                     stop=self.out_of_time, progress=self.progress)
            self.repair_stats["candidates_checked"] += rr.candidates_checked
            left = left[~rr.fixed]
        self.seq = keep[0]
        self.trainer.set_sequence(keep[0], keep[1], keep[2], self.gp)
        self.toc("probe")
        self.progress.update(1, still_colliding=len(left))
        return len(left) < best_n, seq_lab

    def _fruitless_memo(self) -> np.ndarray:
        """(3, N, 4) per search level, the frame around which each waypoint's search checked every candidate
        and found none (NaN: none such). A waypoint's verdict depends only on its own frame and the check
        (the sequence, and the bead model once set up), so the memo holds while both stay the same."""
        key = (self.seq, self._bead is not None and self._bead["rank"])
        m = getattr(self, "_memo", None)
        if m is None or m[0][0] is not key[0] or m[0][1] is not key[1]:
            m = (key, np.full((3, self.N, 4), np.nan))
            self._memo = m
        return m[1]

    def _tree(self):
        """KD-tree of the waypoint positions (built once)."""
        if getattr(self, "_kdtree", None) is None:
            from scipy.spatial import cKDTree

            self._kdtree = cKDTree(self.P)
        return self._kdtree

    def smooth_path(self, Q: torch.Tensor, best: dict, order: np.ndarray):
        """Final collision-constrained smoothing of the frames along the print ``order`` (:mod:`.pathsmooth`)
        under the final sequence's exact check; returns the frames, their exact check and statistics."""
        cfg = self.cfg
        # the exact check of the final state's sequence (the loop may have moved on to another one)
        self.seq = best["seq"]
        self.trainer.set_sequence(best["seq"], best["Tp"], best["lab"], self.gp)
        self.progress.stage("motion: smoothing along the path", cfg.path_smooth_rounds)
        self.tic()
        r = smooth_along_path(Q.numpy().astype(np.float64), self.P, order, self.check_rows, self.shell, self.normal,
                              float(np.sin(np.radians(cfg.sf_angle_deg))), cfg.path_smooth_mm,
                              cfg.path_smooth_gap_mm, cfg.path_smooth_turn_deg, rounds=cfg.path_smooth_rounds,
                              stop=self.out_of_time, progress=self.progress)
        self.toc("path_smooth")
        Qs = torch.as_tensor(r.quaternion, dtype=torch.float32)
        chk = self.check(Qs)
        stats = {"path_smooth_moved": r.moved, "path_smooth_pinned": r.pinned, "path_smooth_rounds": r.rounds,
                 "path_roughness_p99_deg_before": r.roughness_before_deg,
                 "path_roughness_p99_deg": r.roughness_after_deg}
        return Qs, chk, stats

    def out_of_time(self) -> bool:
        lim = self.cfg.time_limit_s
        self.time_limited = bool(lim is not None and time.perf_counter() - self.t0 > lim)
        return self.time_limited

    def setup(self) -> MotionProblem:
        cfg, inp, progress = self.cfg, self.inp, self.progress
        torch.manual_seed(cfg.seed)
        self.wp = wp = validate_waypoints(inp.waypoints)
        self.P = wp["position"].astype(np.float64)
        self.N = N = len(self.P)
        tr = inp.transform
        # head
        self.tic()
        if inp.head_points_mm is not None:
            hp, src = np.asarray(inp.head_points_mm, dtype=np.float64), inp.head_source or "given"
        else:
            hp, src = load_head_points(cfg.head_spacing_mm, cfg.head_include_links, tuple(cfg.head_extra_links or ()),
                                       tip_spacing_mm=cfg.head_tip_spacing_mm, tip_zone_mm=cfg.head_tip_zone_mm,
                                       band_spacing_mm=cfg.head_band_spacing_mm, band_mm=tuple(cfg.head_band_mm))
        self.head = HeadClusters.build(hp, cell_mm=cfg.cluster_mm, tip_clearance_mm=cfg.tip_clearance_mm,
                                       super_cell_mm=cfg.super_cluster_mm)
        self.toc("head")
        # fields on the grid
        progress.stage("motion: field grid", 3)
        self.tic()
        from ..device import pick_device

        dev = pick_device(None if cfg.device == "auto" else cfg.device)
        sdf, gf = inp.sdf.to(dev), inp.guidance.to(dev)
        w = float(np.max(wp["width"])) if len(wp["width"]) else 1.0
        self.grid = FieldGrid.build(sdf, gf, tr, self.P.min(0) - w, self.P.max(0) + w, h=cfg.grid_mm,
                                    margin_mm=3.0 + 2 * cfg.grid_mm, device=dev, progress=progress)
        sdf, gf = inp.sdf.to("cpu"), inp.guidance.to("cpu")
        with torch.no_grad():
            _, gp, _ = self.grid.sample(torch.as_tensor(self.P, dtype=torch.float32))
        self.gp = gp.double().numpy()
        shell = np.asarray(wp["kind"]) == 0
        normal = np.zeros((N, 3))
        if shell.any():
            _, gphi = eval_field_grad(sdf, tr.to_normalized(self.P[shell]))
            normal[shell] = gphi / np.maximum(np.linalg.norm(gphi, axis=1, keepdims=True), 1e-12)
        self.toc("grid")
        # partition graph
        self.tic()
        layers = wp["layer"] if inp.layer_group is None else np.asarray(inp.layer_group)
        self.graph = build_graph(self.P, layers, self.gp, wp["height"], wp["width"], cfg.edge_factor,
                                 cfg.connect_radius_mm, support_window=max(1, int(inp.support_window)))
        lg = self.graph.layer_g
        self.slack_g = 0.5 * float(np.median(np.diff(lg))) if len(lg) > 1 else 1e-3
        self.base = chains(self.graph)
        self.wp_chain = self.base[0][self.graph.node]
        self.toc("partition")
        progress.stage("motion: partition field", 1)
        self.tic()
        self.chain_field = ChainField.train(self.grid, tr, self.P, self.gp, self.wp_chain, len(self.base[1]),
                                            self.slack_g, width=cfg.seq_width, steps=cfg.seq_steps,
                                            lr=cfg.seq_lr, seed=cfg.seed, progress=progress,
                                            snap_radius_mm=self.graph.connect_radius_mm)
        self.toc("sequence")
        progress.update(1, chains=len(self.base[1]), accuracy=self.chain_field.accuracy)
        # quaternion field
        self.trainer = MotionTrainer(cfg, self.P, tr.to_normalized(self.P), wp["direction"], shell, normal,
                                     self.grid, self.head, seed=cfg.seed)
        self.shell, self.normal, self.head_src = shell, normal, src
        self.bead_offset_mm = (float(cfg.bead_offset_mm) if cfg.bead_offset_mm is not None
                               else 0.5 * float(np.median(wp["width"])))
        if cfg.smooth_radius_mm is not None:
            self.smooth_radius_mm = float(cfg.smooth_radius_mm)
        else:
            from scipy.spatial import cKDTree

            sub = self.P[:: max(1, N // 20000)]
            d, _ = cKDTree(self.P).query(sub, k=2)
            self.smooth_radius_mm = 3.0 * max(float(np.median(d[:, 1])), float(np.median(wp["width"])))
        return self

    def solve(self) -> MotionResult:
        cfg, progress, wp, N = self.cfg, self.progress, self.wp, self.N
        shell, normal, src = self.shell, self.normal, self.head_src
        progress.stage("motion: warm-up", cfg.warmup_steps)
        self.tic()
        self.trainer.warmup(cfg.warmup_steps, progress)
        self.toc("warmup")

        cuts: set[int] = set()
        mode = "partition"
        tried_height = False
        dec = decompose(self.graph, cuts, self.base)
        initial_regions = dec.n_regions
        colliding_before = None
        iteration = 0
        best = None
        seq_acc = []
        total_epochs = 0
        frames = None  # the per-waypoint frames of the previous iteration (field + repairs)
        probed = None  # the next iteration's sequence, when a probe built it already
        while True:
            progress.stage(f"motion: sequence (iteration {iteration}, {mode})", 1)
            self.tic()
            self.seq, lab = probed if probed is not None else self.sequence_for(dec, mode)
            seq_acc.append(self.seq.accuracy)
            self.toc("sequence")
            progress.update(1, regions=self.seq.n_regions, accuracy=self.seq.accuracy)
            Tp = self.seq.T(self.gp, lab)
            self.trainer.set_sequence(self.seq, Tp, lab, self.gp)
            progress.stage(f"motion: q field (iteration {iteration})", cfg.epochs)
            Q = self.trainer.predict()
            chk = self.check(Q)
            self.trainer.check = chk
            if colliding_before is None:
                colliding_before = chk.n_colliding
            self.history.append((iteration, 0, chk.n_colliding, chk.n_colliding / N))
            best_it = (chk.n_colliding, Q.clone(), chk)
            stall = 0
            for ep in range(1, cfg.epochs + 1):
                if chk.n_colliding == 0 and ep > cfg.min_epochs:
                    break
                self.tic()
                terms = self.trainer.train_steps(cfg.steps_per_epoch, progress)
                self.toc("train")
                total_epochs += 1
                Q = self.trainer.predict()
                chk = self.check(Q)
                self.trainer.check = chk
                self.history.append((iteration, ep, chk.n_colliding, chk.n_colliding / N))
                progress.update(1, colliding=chk.n_colliding, **{k: round(v, 4) for k, v in terms.items()})
                if chk.n_colliding < best_it[0]:
                    best_it, stall = (chk.n_colliding, Q.clone(), chk), 0
                else:
                    stall += 1
                if best_it[0] == 0 or stall >= cfg.patience or self.out_of_time():
                    break
            n_col, Q, chk = best_it
            field_q = Q.numpy().astype(np.float64)
            if frames is not None and n_col > 0:
                # the previous iteration's frames where they are still collision-free and the field's is not
                prev = self.check(frames)
                use = chk.collides & ~prev.collides
                if use.any():
                    Q = torch.where(torch.as_tensor(use)[:, None], frames, Q)
                    chk = self.check(Q)
                    n_col = chk.n_colliding
            if cfg.repair_rounds > 0 and not self.out_of_time() and (
                    n_col > 0 or (cfg.repair_support_free and not self.support_free(Q.numpy()).all())):
                self.trainer.check = chk
                Q, chk = self.repair(Q, chk, field_q)
                n_col = chk.n_colliding
                self.history.append((iteration, total_epochs, n_col, n_col / N))
            override = _geodesic_deg(Q.numpy().astype(np.float64), field_q) > 0.5
            frames = Q.clone()
            if best is None or n_col < best["n"] or n_col == 0:
                best = {"n": n_col, "Q": Q, "chk": chk, "dec": dec, "mode": mode, "seq": self.seq, "lab": lab,
                        "Tp": Tp, "override": override}
            if n_col == 0 or self.out_of_time():
                break
            # refinement: a refined partition, else the order T = g -- each only if a probe of the waypoints
            # left colliding does not show that it cannot do better
            new_cuts = set(cuts)
            if mode == "partition":
                rows = np.flatnonzero(chk.collides & chk.foreign_above)
                new_cuts |= set((self.graph.layer_rank[rows] + 1).tolist())
                new_cuts = {c for c in new_cuts if 0 < c < self.graph.n_layers}
            iteration += 1
            nxt = []
            if mode == "partition" and new_cuts != cuts and iteration <= cfg.max_refinements:
                nxt.append((new_cuts, "partition"))
            if mode == "partition":
                nxt.append((set(range(1, self.graph.n_layers)), "height"))
            chosen = None
            for cuts_n, mode_n in nxt:
                dec_n = decompose(self.graph, cuts_n, self.base)
                tried_height |= mode_n == "height"
                worth, probed = self.probe_order(dec_n, mode_n, chk.collides, Q, best["n"])
                if worth:
                    chosen = (cuts_n, dec_n, mode_n)
                    break
                self.futile_orders += 1
            if chosen is None:
                break  # nothing left that can do better: report and mark
            dec, mode = chosen[1], chosen[2]
            if mode == "partition":
                cuts = chosen[0]
        # final state
        Q, chk, dec, mode = best["Q"], best["chk"], best["dec"], best["mode"]
        node_region = dec.node_region[self.graph.node]
        order = np.lexsort((np.arange(N), self.graph.layer_rank, node_region))
        ps_stats = {}
        if cfg.path_smooth_mm > 0 and N > 2 and not self.out_of_time():
            Q, chk, ps_stats = self.smooth_path(Q, best, order)
        if cfg.verify_beads:  # the check even when out of time (its contacts are reported), the repair within it
            Q, chk, bead_stats = self.verify_beads(Q, best, order)
            ps_stats.update(bead_stats)
        q = Q.numpy().astype(np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        q[q[:, 0] < 0] *= -1
        z, xa = quat_axes(torch.as_tensor(q))
        z, xa = z.numpy(), xa.numpy()
        # metrics
        P_o = self.P[order]
        conn = float(cfg.connect_radius_mm or 0) or 0.0
        jump_mm = max(5.0, 2.0 * conn, 3.0 * float(np.median(wp["width"])))
        steps = np.linalg.norm(np.diff(P_o, axis=0), axis=1)
        jumps = int((steps > jump_mm).sum())
        sin_a = np.sin(np.radians(cfg.sf_angle_deg))
        sf_final = float(support_free_lpd(z[shell], shell[shell], normal[shell], sin_a).mean()) if shell.any() else 1.0
        d0 = wp["direction"]
        sf_init = float(support_free_lpd(d0[shell], shell[shell], normal[shell], sin_a).mean()) if shell.any() else 1.0
        dev_deg = np.degrees(np.arccos(np.clip((z * d0).sum(1), -1, 1)))
        metrics = {
            "waypoints": N,
            "shell_waypoints": int(shell.sum()),
            "head_points": self.head.n_points,
            "head_source": src,
            "head_extra_links": list(cfg.head_extra_links or ()),
            "colliding_before": int(colliding_before),
            "colliding_after": int(chk.n_colliding),
            "colliding_platform_after": int(chk.platform.sum()),
            "collision_free": bool(chk.n_colliding == 0),
            "iterations": int(iteration),
            "epochs": int(total_epochs),
            "exact_checks": int(self.n_checks),
            "repaired_waypoints": int(best["override"].sum()),
            "repair_rounds": int(self.repair_stats["rounds"]),
            "repair_candidates_checked": int(self.repair_stats["candidates_checked"]),
            "smooth_moves": int(self.repair_stats["smooth_moves"]),
            "smooth_candidates_checked": int(self.repair_stats["smooth_checked"]),
            "smooth_radius_mm": float(self.smooth_radius_mm),
            "final_order": "partition" if mode == "partition" else "T = g (layer by layer)",
            "tried_height_order": bool(tried_height),
            "futile_orders_skipped": int(self.futile_orders),
            "stopped_by_time_limit": bool(getattr(self, "time_limited", False)),
            "cuts": int(len(dec.cuts)),
            "regions_initial": int(initial_regions),
            "regions": int(dec.n_regions),
            "region_changes": int((np.diff(node_region[order]) != 0).sum()),
            "jumps": jumps,
            "jump_threshold_mm": jump_mm,
            "jump_length_mm": float(steps[steps > jump_mm].sum()),
            "graph_nodes": self.graph.n_nodes,
            "graph_edges": self.graph.n_edges,
            "layers": self.graph.n_layers,
            "sequence_accuracy": float(best["seq"].accuracy),
            "sequence_voxel_agreement": float(getattr(self.chain_field, "voxel_agreement", 1.0)),
            "support_free_ratio": sf_final,
            "support_free_ratio_grad_g": sf_init,
            "lpd_change_deg_per_mm": _angle_rate(P_o, z[order], jump_mm),
            "self_rotation_change_deg_per_mm": _angle_rate(P_o, xa[order], jump_mm),
            "lpd_change_deg_per_mm_grad_g": _angle_rate(P_o, d0[order], jump_mm),
            "lpd_deviation_from_grad_g_deg_mean": float(dev_deg.mean()),
            "lpd_deviation_from_grad_g_deg_max": float(dev_deg.max()),
            "grid_mm": cfg.grid_mm,
            "bead_offset_mm": float(best["seq"].material_offset_mm),
            **ps_stats,
            "grid_shape": list(self.grid.shape),
        }
        self.timings["total"] = time.perf_counter() - self.t0
        extra = {"normal": normal, "shell": shell, "direction": d0, "q_unordered": q, "Tp": best["Tp"],
                 "lab": best["lab"], "seq": best["seq"], "grid": self.grid, "head": self.head, "check": chk}
        return MotionResult(order=order, quaternion=q[order], region=node_region[order],
                            collides=chk.collides[order], metrics=metrics, timings=self.timings,
                            history=self.history, extra=extra)


def plan_motion(inp: MotionInputs, cfg: MotionConfig | None = None, progress: Progress | None = None) -> MotionResult:
    """Run the motion stage on in-memory inputs."""
    return MotionProblem(inp, cfg, progress).setup().solve()


def load_inputs(plan: Plan) -> MotionInputs:
    f = plan.path("waypoints.npz")
    if not f.is_file():
        raise PlanError(f"the plan in {plan.root} has no waypoints.npz; run `inf3dp toolpath` first")
    from ..planfiles import load_waypoints_file

    wp = load_waypoints_file(f)
    window, group = partition_layers(plan, wp)
    return MotionInputs(sdf=plan.field("sdf"), guidance=plan.field("guidance"), transform=plan.transform,
                        waypoints=wp, support_window=window, layer_group=group)


def partition_layers(plan: Plan, wp: dict) -> tuple[int, np.ndarray | None]:
    """The partition's layers for the toolpath's layers: with adaptive partial layers (a lattice of iso-values
    refining the regular step 2^r times and merging up to 2^m regular layers) each waypoint's layer is its
    regular layer (lattice index // 2^r, so a refined zone's sub-levels join the layer they subdivide), and
    the support of a waypoint may lie up to 2^m of those layers below (where a zone prints every 2^m-th).
    Otherwise the toolpath's layers and the next layer below. Returns (support window, layer per waypoint)."""
    tp = plan.stage("toolpath") if plan.has_stage("toolpath") else {}
    cfg, met = tp.get("config", {}) or {}, tp.get("metrics", {}) or {}
    if not met.get("adaptive_layers") or not met.get("adaptive_lattice_step_g"):
        return 1, None
    r, m = int(cfg.get("adaptive_max_refine", 0)), int(cfg.get("adaptive_max_merge", 0))
    i = np.rint((np.asarray(wp["g"], dtype=np.float64) - float(met["adaptive_lattice_base_g"]))
                / float(met["adaptive_lattice_step_g"])).astype(np.int64)
    return 2 ** m, np.floor_divide(i, 2 ** r)


def run_motion(plan: Plan, cfg: MotionConfig | None = None, progress: Progress | None = None) -> dict:
    """Stage entry point: ``DIR/waypoints.npz`` + fields -> ``DIR/motion.npz``, pictures, plan.json metrics."""
    cfg = cfg or MotionConfig()
    progress = progress or Progress()
    cfg.validate()
    if cfg.head_extra_links is None:
        # links the whole-arm check of an earlier trajectory stage found colliding go into the head model
        fb = plan.meta.get("robot_feedback") or {}
        cfg = replace(cfg, head_extra_links=tuple(fb.get("head_extra_links") or ()))
    from ..robot.head import EXTRA_LINKS

    bad = [n for n in cfg.head_extra_links if n not in EXTRA_LINKS]
    if bad:
        raise InputError(f"unknown head link(s) {bad}; known: {list(EXTRA_LINKS)}")
    inp = load_inputs(plan)
    res = plan_motion(inp, cfg, progress)
    atomic_savez(plan.path("motion.npz"), order=res.order.astype(np.int64), quaternion=res.quaternion,
                 region=res.region.astype(np.int64), collides=res.collides,
                 history=np.asarray(res.history, dtype=np.float64))
    files = ["motion.npz"]
    if cfg.pictures:
        from .pictures import write_pictures

        progress.stage("motion: pictures", 1)
        t = time.perf_counter()
        files += write_pictures(plan.root, inp, res, cfg)
        res.timings["pictures"] = time.perf_counter() - t
        progress.update(1)
    progress.close_stage()
    plan.record_stage("motion", config=asdict(cfg), metrics=res.metrics, timings=res.timings, files=files)
    return res.metrics

"""Configuration of the motion stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MotionConfig:
    """Settings of ``inf3dp motion`` (paper §4.4 and §5.1; reference settings noted where they differ)."""

    # printing head
    head_spacing_mm: float = 3.0
    """Spacing of the head's surface samples (mm)."""
    head_tip_spacing_mm: float = 0.0
    """Finer spacing of the nozzle's samples below ``head_tip_zone_mm`` (0 = off: ``head_spacing_mm``
    everywhere). 1.5 samples as finely as the robot stage's clearance check; it makes the stage several
    times slower, and ``verify_beads`` closes the remaining difference between the two checks cheaper."""
    head_tip_zone_mm: float = 25.0
    """Tool z below which the nozzle is sampled at ``head_tip_spacing_mm``."""
    head_band_spacing_mm: float = 1.5
    """Spacing of the nozzle's samples with tool z in ``head_band_mm`` (0 = ``head_spacing_mm``): the bottom
    face of the extruder's wide block (44 x 64 mm, 26 mm above the tip) passes over the shell beads at the
    part's walls while the nozzle prints the infill next to them; with 3 mm samples there, 2 mm beads sink in
    between unseen."""
    head_band_mm: tuple[float, float] = (24.0, 32.0)
    """Tool z range sampled at ``head_band_spacing_mm``."""
    head_include_links: bool = True
    """Include the robot's last links/flange in the head model (when the robot stage provides them)."""
    head_extra_links: tuple[str, ...] | None = None
    """Further robot links in the head model (``inf3dp_ros.robot.head.EXTRA_LINKS``; None: the links that the
    plan's last trajectory stage found colliding and reported in ``robot_feedback.head_extra_links``)."""
    bead_offset_mm: float | None = None
    """Printed material is the part grown by this much (mm): the shell beads are centred on the surface, so
    their outer half stands out of the part (None: half the median bead width; at most 1.1 grid voxels)."""
    tip_clearance_mm: float = 0.5
    """Head points closer than this to the tip along +z (the orifice touching the bead it lays) are not checked."""
    cluster_mm: float = 10.0
    """Cell size of the head-point clusters used for conservative culling (mm)."""
    super_cluster_mm: float = 40.0
    """Cell size of the groups of clusters culled first (mm); each cull only skips head points that
    cannot reach material printed before the waypoint, so the sizes change the check's speed only."""

    # fields on a grid
    grid_mm: float = 1.0
    """Voxel size of the cached SDF / guidance grid (mm)."""

    # partition and sequence
    edge_factor: float = 2.0
    """Regions of consecutive layers are joined when closer than edge_factor x mean layer height."""
    connect_radius_mm: float | None = None
    """Waypoints of one layer closer than this are one region (None: from spacing and width)."""
    seq_width: int = 128
    """Hidden width of the partition MLP (x, g) -> l (paper: 256; 128 classifies as well here, 4x cheaper)."""
    seq_steps: int = 600
    """Most Adam steps of the partition MLP (lr seq_lr, cross-entropy); stops early once a probe set of
    waypoints is classified to 99.95 %."""
    seq_lr: float = 1e-3
    """Learning rate of the partition MLP."""

    # quaternion field
    q_width: int = 64
    """Hidden width of the quaternion SIREN 3 -> 4 (reference: 256; a smooth frame field needs far less)."""
    q_depth: int = 3
    """Linear layers of the quaternion SIREN (reference: 5)."""
    q_omega0: float = 8.0
    """First-layer frequency of the quaternion SIREN (reference: 30; lower gives a smoother frame)."""
    q_lr: float = 5e-4
    """Adam learning rate of the quaternion field."""
    warmup_steps: int = 200
    """Warm-up steps aligning R(q)·z with grad g (and R(q)·x with world x made orthogonal)."""
    epochs: int = 40
    """Epochs per refinement iteration; every epoch ends with an exact check of every waypoint."""
    steps_per_epoch: int = 10
    """Optimiser steps per epoch."""
    min_epochs: int = 0
    """Epochs trained before stopping at zero collisions (0: stop as soon as an exact check finds none)."""
    patience: int = 4
    """Stop the epochs of an iteration (go to the repair) after this many epochs without fewer colliding
    waypoints."""
    batch_waypoints: int = 2048
    """Waypoints per step for the support-free and smoothness terms."""
    batch_smooth: int = 512
    """Waypoints per step for the smoothness terms (autograd Jacobians)."""
    batch_pairs: int = 1024
    """(waypoint, head cluster) pairs near printed material per step for the collision term."""
    w_coll: float = 1.0
    """Weight of the collision term: mean penetration depth (mm) of the penetrating sampled head points."""
    w_sf: float = 1.0
    """Weight of the support-free term sigmoid(k_SF (|LPD·n| - sin alpha)) over shell waypoints."""
    max_lpd_tilt_deg: float = 70.0
    """Most angle between the LPD and the vertical (part +z) of a frame chosen by the repair or the
    smoothing (180 = no limit; the field's own frames are not held to it). Frames nearly horizontal bring
    a UR5e's wrist and forearm down to the platform, where no placement of the part clears them."""
    sf_angle_deg: float = 40.0
    """Support-free angle alpha (PLA: 40 degrees)."""
    k_sf: float = 30.0
    """Steepness k_SF of the support-free sigmoid."""
    w_smooth_lpd: float = 0.02
    """Weight of |grad (R(q)·z)|^2 (per normalised unit)."""
    w_smooth_rot: float = 0.02
    """Weight of |grad (R(q)·x)|^2 (per normalised unit)."""
    w_align: float = 0.1
    """Weight of 1 - cos(LPD, grad g) after warm-up (not in the paper: it keeps the LPD near the layer
    normal where no other term constrains it, e.g. infill; 0 = off)."""

    # repair (see inf3dp_ros/motion/repair.py)
    repair_rounds: int = 4
    """Rounds of orientation repair after the epochs of an iteration leave waypoints colliding (0 = off):
    candidate frames around the current one are checked exactly and the nearest collision-free one is kept
    (support-free preferred); then the frames around the repaired ones are smoothed under the same exact
    check. A waypoint that a round leaves colliding is searched with the wide candidate set in the next
    round, then with the dense one."""
    repair_support_free: bool = True
    """Also repair shell waypoints that are collision-free but whose LPD is not support-free (only a
    support-free collision-free candidate replaces their frame)."""
    repair_tilts_deg: tuple[float, ...] = (10.0, 20.0, 30.0, 45.0, 60.0)
    """LPD tilts tried (degrees from the current LPD)."""
    repair_azimuths: int = 8
    """Directions of each tilt."""
    repair_spins_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    """Rotations about the LPD tried (the nozzle is not rotationally symmetric)."""
    repair_wide_tilts_deg: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0,
                                                110.0, 120.0)
    """Tilts of the wide search, for waypoints that a round with the standard set left colliding."""
    repair_wide_azimuths: int = 12
    """Directions of each wide tilt."""
    repair_wide_spins_deg: tuple[float, ...] = tuple(float(a) for a in range(0, 360, 45))
    """Rotations about the LPD of the wide search."""
    repair_dense_tilts_deg: tuple[float, ...] = tuple(float(a) for a in range(5, 181, 5))
    """Tilts of the dense search (around the current frame and around the layer-normal frame), for
    waypoints that the wide search left colliding."""
    repair_dense_azimuths: int = 24
    """Directions of each dense tilt."""
    repair_dense_spins_deg: tuple[float, ...] = tuple(float(a) for a in range(0, 360, 15))
    """Rotations about the LPD of the dense search."""
    repair_dense_max_rows: int = 64
    """Most waypoints given the dense search per round (it checks ~41k frames each; the others wait for the
    next round or the refinement)."""
    repair_budget: int = 1_500_000
    """Most candidate frames checked per repair round."""
    smooth_iterations: int = 60
    """Iterations of the collision-constrained frame smoothing after each repair round (0 = off)."""
    smooth_radius_mm: float | None = None
    """Neighbourhood radius of the smoothing (None: 3 x the median waypoint spacing)."""
    smooth_neighbours: int = 12
    """Nearest waypoints (within the radius) whose frames a frame is smoothed towards."""
    smooth_step: float = 0.7
    """Fraction of the way to the neighbours' mean frame moved per iteration (half of it when rejected)."""
    smooth_tol_deg: float = 0.5
    """A frame whose smoothing move is smaller than this (degrees) stays as it is (not checked): the moves
    shrink geometrically as the smoothing settles, and the last fractions of a degree cost most of the checks."""
    smooth_anchor: float = 0.03
    """Weight of the field's own frame in that mean (frames relax back to the field where unconstrained)."""
    path_smooth_mm: float = 20.0
    """Cut-off wavelength (mm) of the final collision-constrained smoothing of the frames along the print
    order (:mod:`.pathsmooth`; 0 = off): jitter shorter than this is removed, so a robot can follow the
    path at constant nozzle speed within its joint acceleration limits."""
    verify_beads: bool = True
    """Last, check the extruder against the robot stage's material model too (``inf3dp_ros.robot.clearance``:
    one sphere per earlier waypoint in the final print order, the extruder sampled every 1.5 mm, its solid
    filled) and repair the frames it flags under both checks, so that the robot stage's whole-arm check finds
    the extruder clear where this stage does. The two models differ by a fraction of a millimetre (bead
    spheres vs the offset SDF; the SDF model's current layer holds only the material below the layer's
    g value, so the upper half of the beads just laid is missing; the head's sampling). The check runs even
    when ``time_limit_s`` has run out (its contacts are then reported as colliding); the repair only within
    it. Without it the stage is about twice as fast, but the robot stage may find the extruder touching
    beads that this stage's own check passes."""
    bead_smooth_radius_mm: float = 15.0
    """In the repair of what the bead check flags, only frames within this distance (mm) of a repaired
    waypoint are smoothed (0 = no limit): the frames were smoothed along the path already, so an
    unlimited smoothing keeps spreading over the whole print and dominates the bead phase's time."""
    path_smooth_rounds: int = 6
    """Rounds of that smoothing (each pins the refused frames and solves again)."""
    path_smooth_gap_mm: float = 3.0
    """A step longer than this along the print order (a travel move) ends a smoothed run."""
    path_smooth_turn_deg: float = 30.0
    """A frame turn above this between two consecutive waypoints ends a smoothed run (the robot stage's
    ``max_run_rotation_deg`` splits its extrusion runs there too)."""

    # refinement
    max_refinements: int = 6
    """Partition refinements before falling back to the order T = g."""

    time_limit_s: float | None = 1800.0
    """Stop refining after this much wall time and report the best state found (collisions marked)."""
    check_chunk: int = 2048
    """Waypoints per chunk of the exact check."""
    pictures: bool = True
    """Write the PNG pictures."""
    seed: int = 0
    """Random seed (training is deterministic for a given seed and thread count)."""
    device: str = "auto"
    """Torch device: auto, cpu, cuda, cuda:N."""

    def validate(self) -> None:
        """Refuse (InputError, naming the option and its valid range) what the stage cannot run with."""
        from ..errors import InputError
        from ..validation import check_dataclass, check_device

        check_dataclass(self, MOTION_RANGES)
        lo, hi = self.head_band_mm
        if not lo < hi:
            raise InputError(f"head_band_mm = {list(self.head_band_mm)} must be (low, high) with low < high")
        self.device = check_device(self.device)


def _ranges():
    from ..validation import COUNT, FRACTION, NON_NEGATIVE, NON_NEGATIVE_COUNT, POSITIVE, Range

    mm = Range(0.0, None, lo_open=True, unit="mm")
    mm0 = Range(0.0, None, unit="mm")
    return {
        "head_spacing_mm": mm, "head_tip_spacing_mm": mm0, "head_tip_zone_mm": mm0, "head_band_spacing_mm": mm0,
        "head_band_mm": mm0, "bead_offset_mm": mm0, "tip_clearance_mm": mm0, "cluster_mm": mm,
        "super_cluster_mm": mm, "grid_mm": mm, "edge_factor": POSITIVE, "connect_radius_mm": mm,
        "seq_width": COUNT, "seq_steps": COUNT, "seq_lr": POSITIVE, "q_width": COUNT,
        "q_depth": Range(2, None, integer=True), "q_lr": POSITIVE, "q_omega0": POSITIVE,
        "epochs": COUNT, "steps_per_epoch": COUNT,
        "batch_waypoints": COUNT, "batch_smooth": COUNT, "batch_pairs": COUNT,
        "max_lpd_tilt_deg": Range(0.0, 180.0, unit="degrees"),
        "sf_angle_deg": Range(0.0, 90.0, lo_open=True, unit="degrees"), "k_sf": POSITIVE,
        "repair_rounds": NON_NEGATIVE_COUNT, "repair_azimuths": COUNT, "repair_wide_azimuths": COUNT,
        "repair_dense_azimuths": COUNT, "repair_dense_max_rows": COUNT, "repair_budget": COUNT,
        "smooth_radius_mm": mm, "smooth_neighbours": COUNT, "smooth_step": Range(0.0, 1.0, lo_open=True),
        "smooth_anchor": FRACTION, "smooth_tol_deg": Range(0.0, 90.0, unit="degrees"), "path_smooth_mm": mm0,
        "bead_smooth_radius_mm": mm0,
        "path_smooth_rounds": NON_NEGATIVE_COUNT, "path_smooth_gap_mm": mm, "path_smooth_turn_deg": POSITIVE,
        "max_refinements": NON_NEGATIVE_COUNT, "time_limit_s": Range(0.0, None, unit="s"),
        "check_chunk": COUNT, "seed": Range(0, 2**32 - 1, integer=True), "min_epochs": NON_NEGATIVE_COUNT,
        "patience": NON_NEGATIVE_COUNT, "warmup_steps": NON_NEGATIVE_COUNT, "smooth_iterations": NON_NEGATIVE_COUNT,
        "w_coll": NON_NEGATIVE,
    }


MOTION_RANGES = _ranges()
"""Valid ranges of the motion stage's settings (the others: finite, non-negative where the default is)."""

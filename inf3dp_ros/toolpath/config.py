"""Configuration of the toolpath stage (paper §5.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class ToolpathConfig:
    """How shell and infill curves are extracted, projected, resampled and ordered.

    Lengths are in millimetres of the part frame; tolerances marked *normalised* are in units of the
    normalised cube [-1, 1]^3 (1 unit = ``PartTransform.scale_mm`` mm).
    """

    spacing_mm: float = 1.0
    """Target distance Δl between consecutive waypoints along a curve (mm)."""
    layer_height_mm: float = 0.6
    """Target layer height (mm); the iso-value step of g is this times the median ‖∇g‖ on the part."""
    bead_width_mm: float = 1.0
    """Nominal bead width (mm): the width of shell beads, the default infill line distance and inset."""
    layer_height_range_mm: tuple[float, float] | None = None
    """Bead heights the nozzle prints (mm; the printer profile's [0.25 D, 0.65 D]); the stage reports the
    fraction of waypoints within it and where those outside are (None: not checked)."""
    adaptive_layers: bool = True
    """With ``layer_height_range_mm``: where the regular layers' bead height Δu/‖∇g‖ leaves the range, the
    layers adapt on a dyadic lattice of iso-values u_i = u_0 + i·Δu/2^``adaptive_max_refine``: extra partial
    levels between the regular ones where the layers are too thick, only every 2nd, 4th... regular layer
    where they are too thin, each level printed only where its local rule says (see docs/method.md §3.1).
    Bead heights then come from the previous level printed at each waypoint. Off, without a range or with
    explicit ``levels``: the regular layers everywhere."""
    adaptive_max_refine: int = 2
    """Adaptive layers: at most 2^this levels per regular layer (the lattice step is Δu / 2^this)."""
    adaptive_max_merge: int = 2
    """Adaptive layers: at most 2^this regular layers merged into one printed layer."""
    infill: bool = True
    """Also generate infill curves {g = u, ψ = v, φ < -inset} from the plan's infill fields."""
    infill_spacing_mm: float = 4.0
    """Mean distance between neighbouring infill lines (mm); the infill field's ‖∇ψ‖ variation (its
    density) is kept. Up to 1.5 × ``bead_width_mm`` the infill is solid: bead widths follow the local
    line distance; sparser infill keeps the nominal width (never wider than the local distance)."""
    infill_inset_mm: float | None = None
    """Infill curves stop where φ = -inset (mm) so they meet the inner edge of the shell bead;
    ``None``: ``bead_width_mm``."""
    infill_alternate: bool = True
    """With several infill fields, layer k uses field k mod K (a crossing pattern); otherwise every
    layer uses every field."""
    grid_resolution: int = 128
    """Grid cells across the normalised cube (2 units) for the marching-cubes candidates; the grid is
    cropped to the part's bounding box. Only the candidates' topology depends on it: the projection
    makes the waypoints exact."""
    infill_grid_resolution: int | None = None
    """Grid cells across the cube for the infill layers' marching cubes of g; ``None``: half of
    ``grid_resolution`` (infill lines are smooth, the projection makes them exact)."""
    min_curve_mm: float = 2.0
    """Curves shorter than this (mm) are dropped as tiny loops / slivers."""
    singular_threshold: float = 0.3
    """Shell vertices where ‖∇g projected on the surface‖ / ‖∇g‖ is below this are singular (the
    layer is tangent to the surface: tops of branches, bottoms, saddles)."""
    insert_singular_levels: bool = True
    """At a local maximum/minimum of g on the surface that the regular layers leave uncovered by more
    than a quarter layer, add a local layer (only in that cap) so the cap is neither gouged nor collapsed."""
    tolerance: float = 1e-7
    """Projection stops when every waypoint is within this distance (normalised, first order
    |c|/‖∇c‖) of each constraint surface. With float32 evaluations it is at least 3e-6 (the
    rounding noise of a float32 network)."""
    max_projection_iters: int = 25
    """Augmented-Lagrangian iterations per projection at most."""
    penalty: float = 1e4
    """Augmented-Lagrangian penalty ρ (normalised units)."""
    spacing_tolerance: float = 0.03
    """Resampling + projection repeat for a curve until all its spacings are within this fraction of
    the curve's uniform spacing."""
    preproject_ratio: float = 1.0
    """Project the grid candidates before the first resampling when there are fewer of them than
    this times the expected waypoints (then the resampling starts from on-curve polylines)."""
    max_resample_rounds: int = 4
    """At most this many resampling + projection rounds."""
    snap_to_mesh: bool = True
    """For a mesh input: move the shell waypoints onto the input mesh, keeping them on their layer g = u
    (the SDF network's fitting error then no longer shows in the shell; see ``toolpath/snap.py``).
    Waypoints where the input has holes, where the layer is tangent to the surface, or that would move
    more than ``snap_max_move_mm`` stay where the fields put them."""
    snap_max_move_mm: float = 1.0
    """Largest move of a shell waypoint onto the mesh (mm); farther ones are not snapped."""
    max_waypoints: int = 5_000_000
    """Refuse (before the expensive work) when the estimated waypoint count is larger."""
    precision: Literal["auto", "float32", "float64"] = "auto"
    """Floating point type of the field evaluations (positions and the solver are float64).
    ``auto``: float32 for trained networks (faster on a CPU; residuals still reach ~1e-7),
    float64 for analytic fields."""
    device: str = "auto"
    """Torch device for the field evaluations: ``auto`` (CUDA when present), ``cpu``, ``cuda``..."""
    batch_size: int = 16384
    """Points per field evaluation batch (bounds the memory; batches of 8k-16k points keep a small SIREN's
    activations in the CPU's cache)."""
    pictures: bool = True
    """Write PNG pictures into the plan directory."""
    csv: bool = False
    """Also write ``waypoints.csv`` (header row, one row per waypoint)."""

    @classmethod
    def for_printer(cls, printer, **overrides) -> ToolpathConfig:
        """The config with the printer profile's bead width, layer height and its range (which the adaptive
        layers hold), waypoint spacing and infill line distance as defaults (``overrides``: explicit settings,
        which win)."""
        base = {"spacing_mm": printer.spacing_mm, "layer_height_mm": printer.layer_height_mm,
                "bead_width_mm": printer.bead_width_mm, "infill_spacing_mm": printer.infill_spacing,
                "layer_height_range_mm": tuple(printer.layer_range)}
        return cls(**{**base, **overrides})

    def validate(self) -> None:
        """Refuse (InputError, naming the option and its valid range) what the stage cannot run with."""
        from ..validation import check_choice, check_dataclass, check_device

        check_choice("precision", self.precision, ("auto", "float32", "float64"))
        check_dataclass(self, TOOLPATH_RANGES)
        if self.infill_grid_resolution is not None:
            from ..validation import check_number

            check_number("infill_grid_resolution", self.infill_grid_resolution, TOOLPATH_RANGES["grid_resolution"])
        self.device = check_device(self.device)
        r = self.layer_height_range_mm
        if r is not None and not (len(r) == 2 and 0 < r[0] < r[1]):
            from ..errors import InputError

            raise InputError(f"layer_height_range_mm = {list(r)} must be two numbers 0 < lo < hi (mm)")

    @property
    def infill_spacing(self) -> float:
        return float(self.infill_spacing_mm)

    @property
    def infill_inset(self) -> float:
        return float(self.bead_width_mm if self.infill_inset_mm is None else self.infill_inset_mm)


def _ranges():
    from ..validation import COUNT, NON_NEGATIVE, NON_NEGATIVE_COUNT, POSITIVE, Range

    def mm(lo_open: bool = True) -> Range:
        return Range(0.0, None, lo_open=lo_open, unit="mm")

    return {
        "spacing_mm": mm(), "layer_height_mm": mm(), "bead_width_mm": mm(), "infill_spacing_mm": mm(),
        "infill_inset_mm": mm(False), "min_curve_mm": mm(False), "snap_max_move_mm": mm(False),
        "grid_resolution": Range(8, None, integer=True), "tolerance": POSITIVE, "penalty": POSITIVE,
        "max_projection_iters": COUNT, "spacing_tolerance": POSITIVE, "preproject_ratio": NON_NEGATIVE,
        "max_resample_rounds": NON_NEGATIVE_COUNT, "max_waypoints": COUNT, "batch_size": COUNT,
        "singular_threshold": Range(0.0, 1.0),
        "adaptive_max_refine": Range(0, 6, integer=True), "adaptive_max_merge": Range(0, 6, integer=True),
    }


TOOLPATH_RANGES = _ranges()
"""Valid ranges of the toolpath stage's settings (the others: finite, non-negative where the default is)."""

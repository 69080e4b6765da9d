"""Typed configuration of the fields stage, with the ``cpu`` (fast, default here) and ``paper`` presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

from ..errors import InputError
from ..geometry.pose import PoseConfig
from ..validation import COUNT, FRACTION, NON_NEGATIVE_COUNT, POSITIVE, Range
from .siren import SirenConfig


@dataclass
class SDFConfig:
    """Training of the SDF φ (paper §4.1)."""

    net: SirenConfig = field(default_factory=lambda: SirenConfig(width=128, depth=4, omega0=60.0))
    """4x128 with a first-layer frequency of 60: a higher first-layer frequency than the paper's 30 lets the
    small network fit a part's fine detail; exact distances supervise the values, so it does not ring."""
    steps: int = 1400
    """Optimisation steps (the paper trains about 80k steps of a 5x256 network; the supervised 4x128 one
    needs under two thousand)."""
    lr: float = 2e-3
    """Initial Adam learning rate (cosine decay to ``lr_min``; higher than the paper's 1e-4, which suits the
    much longer schedule of its larger network)."""
    lr_min: float = 1e-5
    lr_warmup: float = 0.1
    """Fraction of the steps over which the learning rate ramps up linearly from ~0 to ``lr``."""
    adam_beta2: float = 0.99
    """Adam's second-moment decay (0.999 in the paper's code): a shorter memory follows the cosine-decayed
    rate of a short schedule more closely."""
    surface_batch: int = 6000
    """Surface points per step."""
    space_batch: int = 4000
    """Off-surface points per step, drawn from the pool (``uniform_fraction`` of it uniform in the cube, the
    rest near the surface)."""
    uniform_fraction: float = 0.25
    """Share of the off-surface pool drawn uniformly in the cube (they keep the far field's sign right); the
    rest lies near the surface, where the fit error counts."""
    supervised: bool = True
    """Supervise off-surface points with signed distances: exact ones for meshes (winding-number sign), for
    point clouds the distance to the points' tangent discs with the points' winding-number sign; otherwise
    (point clouds only) the paper's unsupervised off-surface term."""
    w_dist: float = 3000.0
    """Weight of |φ| on the surface."""
    w_normal: float = 0.0
    """Weight of 1 - cos(∇φ, n) on the surface (the paper: 200). 0 for supervised meshes: the exact distances
    already fix the gradient (the unit normal at the surface, |∇φ| = 1 off it), and without gradient terms a
    step needs one backward pass instead of a double backward (about 2.5x cheaper)."""
    w_offsurface: float = 100.0
    """Weight of exp(-γ|φ|) off the surface (unsupervised inputs only)."""
    gamma: float = 100.0
    w_supervised: float = 3000.0
    """Weight of |φ - d| at supervised off-surface points (mesh inputs)."""
    w_eikonal: float = 0.0
    """Weight of ||∇φ| - 1| on all points of a step (0 for supervised meshes, see ``w_normal``)."""
    w_laplacian: float = 0.0
    """Weight of (Δφ)^2, decayed linearly to zero over ``laplacian_until`` of training (0 disables)."""
    laplacian_until: float = 0.3
    laplacian_batch: int = 1000
    near_sigma: tuple[float, ...] = (0.002, 0.01, 0.05, 0.15)
    """Std-devs (normalised units) of the Gaussian offsets that make near-surface samples (the widest one
    reaches into a slender part's interior, which few uniform samples hit)."""
    pool_surface: int = 1_000_000
    """Surface samples drawn once (a large pool: the fit does not learn the samples instead of the surface)."""
    pool_space: int = 500_000


@dataclass
class GuidanceConfig:
    """Two-stage guidance field g (paper §4.2)."""

    net: SirenConfig = field(default_factory=lambda: SirenConfig(width=64, depth=4, omega0=3.0, omega_hidden=30.0))
    """A low first-layer frequency: g is meant to be smooth (which 64 units per layer represent as well as 128,
    at a quarter of the cost per step)."""
    height_steps: int = 100
    """Pre-training steps fitting g to the height z."""
    warmup_steps: int = 200
    stage1_steps: int = 300
    stage2_steps: int = 300
    lr: float = 1e-4
    surface_points: int = 20_000
    """Size of the surface point pool (curvature directions are computed once on it)."""
    interior_points: int = 20_000
    batch: int = 3000
    support_free_angle_deg: float = 40.0
    """α: a printing direction is support-free when |d·n| <= sin α."""
    k_sf: float = 30.0
    base_height_mm: float = 5.0
    """Height h of the bottom band Ω_b where ∇g is pushed towards +z (Neumann base condition)."""
    w_base: float = 10.0
    w_curvature: float = 1.0
    """Warm-up: alignment of ∇g with the minimum principal curvature direction (sign-free)."""
    w_smooth_surface: float = 1e-3
    """Stage 1: Dirichlet energy of the projected gradient v_T along the surface."""
    fd_eps: float = 0.01
    """Finite-difference step (normalised units) of the surface Dirichlet energy."""
    w_sf: float = 3.0
    """Stage 1: relaxed support-free term σ(k_SF(|ĝ·n| - sin α))."""
    w_keep_curvature: float = 0.1
    """Stage 1: keeps the warm-up's curvature alignment as a weak prior (0 disables)."""
    w_smooth_interior: float = 1.0
    """Stage 2: Dirichlet term ∫_Ω |∇g|^2."""
    w_align: float = 2.0
    """Stage 2: alignment 1 - <∇g, v_T> with the stage-1 tangent field at the surface."""
    w_length: float = 0.5
    """Stage 2: (|∇g| - 1)^2 on surface and interior samples (uniform layer thickness; 0 disables)."""
    w_sf_stage2: float = 3.0
    """Stage 2: support-free term on the surface (0 disables, as in the authors' code)."""
    w_upward: float = 20.0
    """Stages 1 and 2: mean relu(-ĝ·z)^2, i.e. ∇g (the initial printing direction) should not point down.
    The print grows from the platform and the head comes from above: where g decreases upwards, material
    printed early hangs above material printed later, which no head orientation clears (at a weaker weight,
    such pockets stay where the support-free term pulls the other way, e.g. under a bunny's chin). Not in
    the paper (its support-free condition is sign-free); 0 disables."""
    w_grow: float = 5.0
    """Warm-up and stages 1 and 2: mean relu(-ĝ·∇̂d_b)^2 with d_b the distance through the part from its base
    band (``inf3dp_ros.fields.growth``): the layers sweep away from the base through the part, so none starts
    as an island in mid-air. Not in the paper; 0 disables."""
    grow_grid_res: int = 96
    """Cells per axis of the grid on which d_b is computed (normalised domain)."""
    singularity_eps: float = 1e-2
    """A surface point is singular when |v_T| < eps · median |v_T|."""


@dataclass
class InfillConfig:
    """Infill fields ψ_k (paper §4.3)."""

    pattern: Literal["none", "cross", "diamond", "hex"] = "cross"
    density: Literal["constant", "feature"] = "constant"
    """ρ constant, or larger (denser infill) where the local feature size is small."""
    net: SirenConfig = field(default_factory=lambda: SirenConfig(width=64, depth=3, omega0=5.0, omega_hidden=30.0))
    steps: int = 300
    lr: float = 1e-4
    batch: int = 4000
    interior_points: int = 30_000
    d_ref: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """Reference direction for the infill orientation."""
    beta_deg: float = 0.0
    """Rotation of the first infill field around ∇g (the others follow the pattern's angles)."""
    rho: float = 1.0
    """Target |∇ψ| (normalised units); infill spacing = Δv / ρ."""
    feature_gain: float = 1.0
    """Variable density: ρ(x) = rho · (1 + gain · (1 - lfs(x)/max lfs))."""
    w_density: float = 10.0
    w_sf: float = 1.0
    w_ref: float = 20.0
    w_smooth: float = 1e-3
    """Weight of the paper's smoothness term ∫|∇ψ|^2 (at this weight it shrinks |∇ψ| below ρ by about 1e-4)."""

    def betas(self) -> list[float]:
        base = self.beta_deg
        return {"none": [], "cross": [base, base + 90.0], "diamond": [base + 45.0, base - 45.0],
                "hex": [base, base + 60.0, base + 120.0]}[self.pattern]


@dataclass
class FieldsConfig:
    """Everything the fields stage needs."""

    preset: Literal["cpu", "paper"] = "cpu"
    height_mm: float = 150.0
    up: Literal["x", "y", "z", "-x", "-y", "-z", "auto"] = "z"
    """Axis of the model file that points up; ``auto``: the pose search (``pose``) chooses the pose."""
    rotation: tuple[float, ...] = ()
    """A file -> part rotation (9 numbers, row-major) used instead of ``up``; the stage records the one it used."""
    pose: PoseConfig = field(default_factory=PoseConfig)
    """The pose search (``up = auto``); its support-free angle is the guidance's."""
    device: str = "auto"
    seed: int = 0
    sdf: SDFConfig = field(default_factory=SDFConfig)
    """SDF training for mesh inputs (supervised by exact signed distances)."""
    sdf_scan: SDFConfig = field(default_factory=lambda: SDFConfig(pool_surface=250_000, surface_batch=3000,
                                                                  space_batch=2000))
    """SDF training for point clouds: the mesh recipe, supervised by the distances to the scan points' tangent
    discs with the points' winding-number sign, at half the points per step (a scan's surface is known only
    at its points; the bundled 16k-point scan fits within the mesh recipe's accuracy targets at half the cost,
    as ``benchmarks/fields_bench.py`` measures). ``supervised = False``: the paper's
    unsupervised terms, for which ``w_normal``, ``w_eikonal`` and ``w_laplacian`` must be set, e.g. 100, 50
    and 0.1, with a first-layer frequency of 30 and a rate of 5e-4)."""
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    infill: InfillConfig = field(default_factory=InfillConfig)
    pictures: bool = True

    def to_dict(self) -> dict:
        return asdict(self)

    def validate(self) -> None:
        """Refuse (InputError, naming the field and its valid range) what the stage cannot run with: a
        non-finite or out-of-range number, a part taller than any supported robot reaches, an unknown
        choice, a device this machine does not have."""
        from ..validation import check_choice, check_dataclass, check_device, check_number, height_range

        check_choice("preset", self.preset, ("cpu", "paper"))
        check_choice("up", self.up, ("x", "y", "z", "-x", "-y", "-z", "auto"))
        if self.rotation and len(self.rotation) != 9:
            raise InputError(f"rotation = {list(self.rotation)} must be 9 numbers (a 3x3 matrix, row-major)")
        check_choice("infill.pattern", self.infill.pattern, ("none", "cross", "diamond", "hex"))
        check_choice("infill.density", self.infill.density, ("constant", "feature"))
        check_number("height_mm", self.height_mm, height_range(None))
        check_dataclass(self, FIELDS_RANGES)
        for name, sc in (("sdf", self.sdf), ("sdf_scan", self.sdf_scan)):
            if not sc.supervised and sc.w_normal <= 0 and sc.w_eikonal <= 0:
                raise InputError(f"{name}.supervised = false needs a gradient term ({name}.w_normal or "
                                 f"{name}.w_eikonal > 0, e.g. 100 and 50): without distances or gradient terms "
                                 "nothing shapes the SDF off the surface")
        d = [float(v) for v in self.infill.d_ref]
        if len(d) != 3 or sum(v * v for v in d) < 1e-12:
            raise InputError(f"infill.d_ref = {list(self.infill.d_ref)} must be a non-zero 3-vector")
        self.device = check_device(self.device)


def preset(name: Literal["cpu", "paper"], **overrides) -> FieldsConfig:
    """The ``cpu`` preset (4×128 SDF, short schedules: minutes on 2 cores) or the ``paper`` preset
    (5×256 SIRENs and the paper's schedules; meant for a CUDA GPU)."""
    if name == "cpu":
        cfg = FieldsConfig(preset="cpu")
    elif name == "paper":
        big = lambda **kw: SirenConfig(width=256, depth=5, **kw)  # noqa: E731
        cfg = FieldsConfig(
            preset="paper",
            sdf=SDFConfig(net=big(), steps=80_000, lr=1e-4, lr_min=1e-4, adam_beta2=0.999, surface_batch=2000,
                          space_batch=20_000, uniform_fraction=0.5, w_normal=100.0, w_eikonal=10.0,
                          w_laplacian=0.1, near_sigma=(0.002, 0.01, 0.05), pool_space=1_000_000),
            sdf_scan=SDFConfig(net=big(), steps=80_000, lr=1e-4, lr_min=1e-4, adam_beta2=0.999, supervised=False,
                               surface_batch=2000, space_batch=20_000, uniform_fraction=0.5, w_normal=100.0,
                               w_eikonal=50.0, w_laplacian=0.1, near_sigma=(0.002, 0.01, 0.05),
                               pool_surface=1_000_000, pool_space=1_000_000),
            guidance=GuidanceConfig(net=big(omega0=3.0), warmup_steps=500, stage1_steps=1000, stage2_steps=1000,
                                    surface_points=100_000, interior_points=100_000, batch=5000),
            infill=InfillConfig(net=big(omega0=5.0), steps=1000, batch=10_000, interior_points=100_000),
        )
    else:
        raise ValueError(f"unknown preset {name!r}; use 'cpu' or 'paper'")
    return replace(cfg, **overrides) if overrides else cfg


def _net_ranges(prefix: str) -> dict[str, Range]:
    return {f"{prefix}.width": COUNT, f"{prefix}.depth": Range(2, None, integer=True),
            f"{prefix}.in_features": Range(3, 3, integer=True), f"{prefix}.out_features": Range(1, 1, integer=True),
            f"{prefix}.omega0": POSITIVE, f"{prefix}.omega_hidden": POSITIVE}


FIELDS_RANGES: dict[str, Range] = {
    "seed": Range(0, 2**32 - 1, integer=True),
    **{f"{s}.{k}": r for s in ("sdf", "sdf_scan") for k, r in (
        ("steps", COUNT), ("lr", POSITIVE), ("lr_min", POSITIVE), ("lr_warmup", FRACTION),
        ("surface_batch", COUNT), ("space_batch", COUNT), ("laplacian_until", FRACTION),
        ("laplacian_batch", COUNT), ("near_sigma", POSITIVE), ("pool_surface", COUNT), ("pool_space", COUNT),
        ("gamma", POSITIVE), ("adam_beta2", Range(0.0, 1.0, hi_open=True)),
        ("uniform_fraction", FRACTION))},
    **_net_ranges("sdf.net"), **_net_ranges("sdf_scan.net"), **_net_ranges("guidance.net"),
    **_net_ranges("infill.net"),
    "guidance.height_steps": NON_NEGATIVE_COUNT, "guidance.warmup_steps": NON_NEGATIVE_COUNT,
    "guidance.stage1_steps": NON_NEGATIVE_COUNT, "guidance.stage2_steps": NON_NEGATIVE_COUNT,
    "guidance.lr": POSITIVE, "guidance.surface_points": COUNT, "guidance.interior_points": COUNT,
    "guidance.batch": COUNT, "guidance.support_free_angle_deg": Range(0.0, 90.0, lo_open=True, unit="degrees"),
    "guidance.fd_eps": POSITIVE, "guidance.grow_grid_res": Range(8, None, integer=True),
    "guidance.singularity_eps": POSITIVE,
    "infill.steps": NON_NEGATIVE_COUNT, "infill.lr": POSITIVE, "infill.batch": COUNT,
    "infill.interior_points": COUNT, "infill.rho": POSITIVE, "infill.d_ref": Range(),
    "infill.beta_deg": Range(-360.0, 360.0, unit="degrees"),
    "rotation": Range(-1.0, 1.0), "pose.directions": COUNT, "pose.turns": COUNT,
    "pose.samples": Range(100, None, integer=True),
    "pose.ray_samples": COUNT, "pose.grid": Range(8, 256, integer=True), "pose.contact_mm": POSITIVE,
    "pose.reach_mm": POSITIVE, "pose.descent_deg": Range(0.0, 90.0, hi_open=True, unit="degrees"),
    "pose.max_radius_mm": POSITIVE, "pose.support_free_angle_deg": Range(0.0, 90.0, lo_open=True, unit="degrees"),
}
"""Valid ranges of the fields stage's settings (the others: finite, non-negative where the default is)."""

"""Collision-free motion (paper §4.4, §5.1, Algorithm 1).

* :mod:`.partition` -- layer regions, the partition graph and its decomposition into continuous regions
* :mod:`.sequence`  -- the region classifier field l(x, g) and the print sequence T = g + l * S
* :mod:`.grid`      -- the SDF / guidance fields cached on a voxel grid for fast, differentiable queries
* :mod:`.tvsdf`     -- the time-varying SDF phi_T(p, x) and the exact per-waypoint collision check
* :mod:`.qfield`    -- the quaternion motion field q(x) and its training
* :mod:`.pipeline`  -- :func:`run_motion` (plan directory in, ``motion.npz`` out) and the refinement loop
"""

from .config import MotionConfig

__all__ = ["MotionConfig"]

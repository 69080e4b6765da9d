"""Toolpath stage (paper §5.2): ordered, evenly spaced waypoints on {g = u, φ = 0} and {g = u, ψ = v, φ < 0}.

Library entry points: :func:`generate_toolpath` (fields in, :class:`Toolpath` out) and
:func:`inf3dp_ros.toolpath.pipeline.run_toolpath` (on a plan directory).
"""

from .config import ToolpathConfig
from .core import Toolpath, generate_toolpath

__all__ = ["ToolpathConfig", "Toolpath", "generate_toolpath"]

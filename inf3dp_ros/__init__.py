"""inf3dp_ros: INF-3DP (implicit neural fields for collision-free multi-axis 3D printing).

The library is ROS-free: every stage is a plain Python API with a typed configuration.

    from inf3dp_ros import Plan
    plan = Plan.load("out/bunny")
    d_mm = plan.sdf(points_mm)       # signed distance in mm, negative inside
    g = plan.guidance(points_mm)     # guidance field value

Stages (subpackages): ``geometry`` (input models, normalisation), ``fields`` (SDF, guidance, infill),
``toolpath`` (waypoints), ``motion`` (partition, sequence, quaternion field), ``robot`` (UR5e, IK,
timing, extrusion), ``ros_io`` (MCAP recording helpers shared by the nodes).
"""

__version__ = "0.1.0"

__all__ = ["Plan", "__version__"]


def __getattr__(name):  # lazy: keep `import inf3dp_ros` (and `inf3dp --help`) light
    if name == "Plan":
        from .plan import Plan

        return Plan
    raise AttributeError(name)

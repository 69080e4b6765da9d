"""Input models: triangle meshes and oriented point clouds, repaired into one solid, posed on the platform
(``up`` or the pose search), scaled to a print height and normalised."""

from .part import Part, PartConfig, load_part
from .pose import PoseConfig, PoseResult, search_pose
from .repair import RepairConfig

__all__ = ["Part", "PartConfig", "PoseConfig", "PoseResult", "RepairConfig", "load_part", "search_pose"]

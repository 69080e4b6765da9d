"""Input models: triangle meshes and oriented point clouds, scaled to a print height and normalised."""

from .part import Part, PartConfig, load_part

__all__ = ["Part", "PartConfig", "load_part"]

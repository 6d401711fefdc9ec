"""Camera-to-BEV view transforms: ``LSSTransform`` (lift-splat, with optional depth input)."""

from nsmae.models.view_transforms.lss import LSSTransform, project_points_to_depth

__all__ = ["LSSTransform", "project_points_to_depth"]

"""Task heads of the detectors (MODELS): detection (CenterHead, TransFusionHead, AnchorHead3D) and BEV map
segmentation (BEVSegHead). NS-MAE pre-training drops them; fine-tuning trains them from scratch.

The detection contract every head follows:

- ``head(feats)`` on a (B, C, Y, X) BEV map (rows along lidar y, columns along x, cell (0, 0) at
  ``point_cloud_range[:2]``) -> raw predictions;
- ``head.loss(preds, gt_bboxes_3d, gt_labels_3d)`` with per-sample (M, 9) lidar-frame boxes
  ``(x, y, z, dx, dy, dz, yaw, vx, vy)`` (geometric centre; NaN velocity = unknown, no velocity loss) and
  (M,) labels into the detector's ``classes`` -> a dict of ``loss*`` terms;
- ``head.predict(preds)`` -> one dict per sample: ``boxes_3d`` (K, 9) or (K, 7), ``scores_3d`` (K,),
  ``labels_3d`` (K,).
"""

from nsmae.models.heads.anchor_head import AnchorHead3D
from nsmae.models.heads.bev_seg_head import BEVSegHead
from nsmae.models.heads.center_head import CenterHead
from nsmae.models.heads.transfusion_head import TransFusionHead

__all__ = ["AnchorHead3D", "BEVSegHead", "CenterHead", "TransFusionHead"]

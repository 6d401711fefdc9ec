# BEVFusion LC BEV map segmentation on nuScenes at the paper's scale, trained from scratch (Table 4; the 100 % column
# of Table 5's segmentation rows): the embedding and decoder of the detection config, the map head only (six layers
# on [-50, 50] m at 0.5 m, focal loss), scored by BEVSegMetric (per-layer IoU at the best threshold, mIoU). The lidar
# keeps the 0.075 m voxels of detection (the paper unifies them; BEVFusion's own segmentation used 0.1 m).
# The map targets come from the converter's rasters (the nuScenes map expansion must be under data/nuscenes/maps/
# when converting; without it the samples have no map and training stops with a DataError).
_base_ = ["./bevfusion-swint_9sweeps-256x704_20e_nuscenes.py"]
model = dict(heads=dict(_delete_=True, map=map_head))
val_evaluator = map_metric
test_evaluator = val_evaluator
checkpoint = dict(save_best="mIoU", rule="greater")

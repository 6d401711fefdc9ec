# BEVDet C BEV map segmentation on nuScenes, trained from scratch (Table 4, BEVDet): the camera embedding and BEV
# decoder of bevdet-swint_20e_nuscenes.py with BEVFusion's map head (six layers on [-50, 50] m at 0.5 m, focal loss)
# in place of CenterHead, scored by BEVSegMetric. Map targets: the converter's rasters (nuScenes map expansion).
_base_ = ["./bevdet-swint_20e_nuscenes.py"]
model = dict(heads=dict(_delete_=True, map=map_head))
val_evaluator = map_metric
test_evaluator = val_evaluator
checkpoint = dict(save_best="mIoU", rule="greater")

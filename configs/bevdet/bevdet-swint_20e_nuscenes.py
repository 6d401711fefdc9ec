# BEVDet C (camera only) 3D detection on nuScenes at the paper's scale, trained from scratch (Table 3, BEVDet, 20
# epochs): BEVFusion's BEVDet (the paper's footnote: "an efficient implementation of BEVDet in BEVFusion"), i.e. the
# BEVFusion camera branch (Swin-T + GeneralizedLSSFPN + LSS, 80 x 180 x 180) as the embedding, SECOND + SECONDFPN and
# CenterHead with the six task groups. Six cameras at 256 x 704; the lidar is still loaded by the shared pipeline (the
# NS-MAE pre-training of this embedding renders depth against it), the detector reads only the images.
# Schedule and batch as BEVFusion: 20 epochs, AdamW 1e-4, one-cycle, 2 per GPU on 8 GPUs.
_base_ = ["../_base_/models/bevdet_paper.py", "../_base_/datasets/nuscenes_paper.py",
          "../_base_/default_runtime.py", "../_base_/schedules/finetune_20e.py"]
train_dataloader = dict(batch_size=2)
val_evaluator = nusc_metric
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="NDS", rule="greater")

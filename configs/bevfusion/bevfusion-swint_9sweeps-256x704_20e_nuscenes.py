# BEVFusion LC (camera + lidar) 3D detection on nuScenes at the paper's scale, trained from scratch (Table 1, 9 sweeps,
# 256 x 704; also the 100 % column of Table 5): Swin-T + GeneralizedLSSFPN + LSS and the 0.075 m VoxelNet, ConvFuser,
# SECOND + SECONDFPN, TransFusionHead (no map head: BEVFusion trains detection and segmentation as separate models).
# 20 epochs, AdamW lr 1e-4, weight decay 0.01, one-cycle, gradient clip 35, no CBGS (docs/method.md "Hyper-parameters").
# Data: the converter's infos (configs/_base_/datasets/nuscenes_paper.py: 9 sweeps, six cameras at 256 x 704):
#   python data_tools/convert_nuscenes.py --root data/nuscenes --version v1.0-trainval \
#       --out data/nuscenes/nsmae_infos --max-sweeps 9
# Batch: 2 samples per GPU on 8 GPUs (torchrun --nproc_per_node 8 train.py THIS --launcher pytorch), 16 in all, as
# the authors' code. bevfusion-swint_nsmae_9sweeps-256x704_20e_nuscenes.py starts the same model from NS-MAE.
import math

_base_ = ["../_base_/models/bevfusion_paper.py", "../_base_/datasets/nuscenes_paper.py",
          "../_base_/default_runtime.py", "../_base_/schedules/finetune_20e.py"]
model = dict(heads=dict(map=None))
train_dataloader = dict(batch_size=2)
val_evaluator = nusc_metric
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="NDS", rule="greater")

# The run's length in iterations, for the label-efficient configs (label_efficient/): the paper fine-tunes every
# label ratio "for the same iterations as the default fine-tuning setting (100 %)". One epoch of the 100 % train
# split (nuScenes v1.0-trainval: 28130 keyframes) is ceil(ceil(28130 / 8 GPUs) / 2 per GPU) = 1759 iterations (the
# distributed sampler pads each rank to ceil(n / 8) samples; the last batch is kept), so 20 epochs = 35180.
nusc_train_samples = 28130
num_gpus = 8
iters_per_epoch = math.ceil(math.ceil(nusc_train_samples / num_gpus) / train_dataloader["batch_size"])
max_iters_100pct = train_cfg["max_epochs"] * iters_per_epoch

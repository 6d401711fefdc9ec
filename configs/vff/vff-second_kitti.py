# VFF-SECOND (camera-lidar: ResNet-50 C3 features fused into the voxel features, SECOND, anchor head) trained
# on KITTI at the paper's size, 80 epochs from scratch; an NS-MAE fine-tune sets load_from to the exported
# embedding (only decoder.* and heads.* are then newly initialised). Data: configs/_base_/datasets/kitti_paper.py.
# The model base (configs/_base_/models/vff_second_kitti.py) comes in through the dataset base, which reads its
# geometry; listing it here too would define its keys twice.
_base_ = ["../_base_/datasets/kitti_paper.py", "../_base_/default_runtime.py",
          "../_base_/schedules/finetune_80e_kitti.py"]
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best="Car_3d_moderate", rule="greater")

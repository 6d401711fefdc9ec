# Table 5, label-efficient detection, 10 % of the labels, "+ NS-MAE":
# bevfusion-swint_9sweeps-256x704-10pct_20e_nuscenes.py (same labelled subset, same 35180 iterations) from the
# embedding of configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py (pre-trained on every train keyframe, without
# labels; exported with data_tools/export_embedding.py).
_base_ = ["./bevfusion-swint_9sweeps-256x704-10pct_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth"

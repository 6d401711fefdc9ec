# Table 5, label-efficient BEV map segmentation, 10 % of the labels, "+ NS-MAE":
# bevfusion-swint_seg_9sweeps-256x704-10pct_20e_nuscenes.py from the embedding of
# configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py (exported with data_tools/export_embedding.py).
_base_ = ["./bevfusion-swint_seg_9sweeps-256x704-10pct_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth"

# bevfusion-swint_seg_9sweeps-256x704_20e_nuscenes.py fine-tuned from the NS-MAE embedding of
# configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py (Table 4, BEVFusion "+ NS-MAE"); export it with
#   python data_tools/export_embedding.py work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/best_per_RMSE.pth \
#       work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth
_base_ = ["./bevfusion-swint_seg_9sweeps-256x704_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth"

# bevfusion-swint_9sweeps-256x704_20e_nuscenes.py fine-tuned from the NS-MAE pre-trained embedding (Table 1,
# "+ NS-MAE", 9 sweeps, 256 x 704): pre-train configs/nsmae/nsmae_bevfusion-swint_pretrain_nuscenes.py, then
#   python data_tools/export_embedding.py work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/best_per_RMSE.pth \
#       work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth
# Only decoder.* and heads.* start fresh (the runner lists the missing keys when it loads the file).
_base_ = ["./bevfusion-swint_9sweeps-256x704_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevfusion-swint_pretrain_nuscenes/embedding.pth"

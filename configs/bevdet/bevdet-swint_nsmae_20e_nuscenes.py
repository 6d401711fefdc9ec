# bevdet-swint_20e_nuscenes.py fine-tuned from the NS-MAE camera embedding (Table 3, BEVDet "+ NS-MAE"): pre-train
# configs/nsmae/nsmae_bevdet_pretrain_nuscenes.py, then
#   python data_tools/export_embedding.py work_dirs/nsmae_bevdet_pretrain_nuscenes/best_per_RMSE.pth \
#       work_dirs/nsmae_bevdet_pretrain_nuscenes/embedding.pth
_base_ = ["./bevdet-swint_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevdet_pretrain_nuscenes/embedding.pth"

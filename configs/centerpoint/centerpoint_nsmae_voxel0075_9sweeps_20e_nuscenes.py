# centerpoint_voxel0075_9sweeps_20e_nuscenes.py fine-tuned from the NS-MAE lidar embedding (Table 3, CenterPoint
# "+ NS-MAE"): pre-train configs/nsmae/nsmae_centerpoint_pretrain_nuscenes.py, then
#   python data_tools/export_embedding.py work_dirs/nsmae_centerpoint_pretrain_nuscenes/best_bev_RMSE.pth \
#       work_dirs/nsmae_centerpoint_pretrain_nuscenes/embedding.pth
_base_ = ["./centerpoint_voxel0075_9sweeps_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_centerpoint_pretrain_nuscenes/embedding.pth"

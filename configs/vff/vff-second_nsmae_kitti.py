# vff-second_kitti.py fine-tuned from the NS-MAE pre-trained embedding
# (configs/nsmae/nsmae_vff-second_pretrain_kitti.py,
# exported with data_tools/export_embedding.py).
_base_ = ["./vff-second_kitti.py"]
load_from = "work_dirs/nsmae_vff-second_pretrain_kitti/embedding.pth"

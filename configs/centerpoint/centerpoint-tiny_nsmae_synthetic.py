# centerpoint-tiny_synthetic.py fine-tuned from the NS-MAE pre-trained lidar embedding
# (configs/nsmae/nsmae_centerpoint-tiny_pretrain_synthetic.py, exported with data_tools/export_embedding.py).
_base_ = ["./centerpoint-tiny_synthetic.py"]
load_from = "work_dirs/nsmae_centerpoint-tiny_pretrain_synthetic/embedding.pth"

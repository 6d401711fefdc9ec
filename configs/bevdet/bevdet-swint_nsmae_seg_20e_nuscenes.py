# bevdet-swint_seg_20e_nuscenes.py fine-tuned from the NS-MAE camera embedding of
# configs/nsmae/nsmae_bevdet_pretrain_nuscenes.py (Table 4, BEVDet "+ NS-MAE").
_base_ = ["./bevdet-swint_seg_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevdet_pretrain_nuscenes/embedding.pth"

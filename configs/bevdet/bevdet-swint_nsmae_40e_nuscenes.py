# bevdet-swint_40e_nuscenes.py (40 epochs) fine-tuned from the NS-MAE camera embedding of
# configs/nsmae/nsmae_bevdet_pretrain_nuscenes.py (Table 3, BEVDet "2x + NS-MAE").
_base_ = ["./bevdet-swint_40e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevdet_pretrain_nuscenes/embedding.pth"

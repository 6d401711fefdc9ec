# bevfusion-swint_1sweep-128x352_20e_nuscenes.py fine-tuned from the NS-MAE embedding pre-trained at the same input
# size (Table 1, first row "+ NS-MAE"; Table 6, "Default"): pre-train
# configs/nsmae/nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py, then
#   W=work_dirs/nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes
#   python data_tools/export_embedding.py $W/best_per_RMSE.pth $W/embedding.pth
# The other Table 6 rows fine-tune this config from their own pre-training (configs/nsmae/ablation_paper/) with
# --load-from work_dirs/<row config>/embedding.pth (docs/benchmarks.md).
_base_ = ["./bevfusion-swint_1sweep-128x352_20e_nuscenes.py"]
load_from = "work_dirs/nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes/embedding.pth"

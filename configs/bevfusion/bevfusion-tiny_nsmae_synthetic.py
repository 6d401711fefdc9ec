# bevfusion-tiny_synthetic.py fine-tuned from the NS-MAE pre-trained embedding: export it with
#   python data_tools/export_embedding.py work_dirs/nsmae_bevfusion-tiny_pretrain_synthetic/latest.pth \
#       work_dirs/nsmae_bevfusion-tiny_pretrain_synthetic/embedding.pth
# The runner reports the missing keys: only decoder.* and heads.* (the task side) are newly initialised.
_base_ = ["./bevfusion-tiny_synthetic.py"]
load_from = "work_dirs/nsmae_bevfusion-tiny_pretrain_synthetic/embedding.pth"

# `make demo`: the main job end to end on a small embedded dataset in about 15 minutes on 2 CPU cores.
# NS-MAE pre-training of the tiny BEVFusion, then fine-tuning with 10 % of the labels from scratch and from
# the pre-trained embedding (same iterations, same labelled frames), both evaluated; one table.
_base_ = ["./bevfusion-tiny_synthetic.py"]
data_root = "data/synthetic"
dataset = dict(scenes=10, frames_per_scene=10, sweeps=0, seed=0, workers=2)  # 80 train / 20 val frames
work_dir = "work_dirs/demo"
ratios = [0.1]
seeds = [0]
pretrain_options = {"train_cfg.max_epochs": 8}
finetune_iters = 120
visualize = True  # rendered colour / depth PNGs of the pre-training, boxes drawn for every fine-tune

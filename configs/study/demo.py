# `make demo`: the main job end to end on a small embedded dataset in about 15 minutes on 2 CPU cores.
# NS-MAE pre-training of the tiny BEVFusion on every training frame (no labels), then fine-tuning with 25 % of
# the labels from scratch and from the pre-trained embedding (same iterations, same labelled frames), both
# evaluated; one table. The converged comparison at 1 / 5 / 10 / 100 % is the study
# (configs/study/bevfusion-tiny_synthetic.py).
_base_ = ["./bevfusion-tiny_synthetic.py"]
data_root = "data/synthetic"
# every key stated: the study base's val_scenes=12 would otherwise merge in (and exceed the 10 scenes)
dataset = dict(scenes=10, val_scenes=2, frames_per_scene=10, sweeps=0, seed=0, workers=2)  # 80 train / 20 val
work_dir = "work_dirs/demo"
# 25 % = 2 of the 8 training scenes (20 labelled frames): 200 iterations of batch 2 are enough for both inits
# to detect cars (a trial: car AP 48 from scratch at 200, 49 at 250); at 10 % (one scene) and 120 iterations
# neither had started (mAP 0.0 both ways). Four evaluations per fine-tune draw its learning curve.
ratios = [0.25]
seeds = [0]
pretrain_options = {"train_cfg.max_epochs": 8}
finetune_iters = 200
finetune_evals = 4
visualize = True  # rendered colour / depth PNGs of the pre-training, boxes drawn for every fine-tune

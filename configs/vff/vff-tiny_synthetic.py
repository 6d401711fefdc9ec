# The tiny VFF-like detector (configs/_base_/models/vff_tiny.py) on the embedded synthetic data, trained from
# scratch: CenterHead detection and BEV map segmentation, the tiny BEVFusion's pipelines and schedule.
_base_ = ["../_base_/models/vff_tiny.py", "../_base_/datasets/synthetic_tiny_det_eval.py",
          "../_base_/default_runtime.py", "../_base_/schedules/finetune_synthetic.py"]
val_evaluator = [nusc_metric, map_metric]
test_evaluator = val_evaluator
checkpoint = dict(interval=1, max_keep_ckpts=2, save_best="NDS", rule="greater")

# Table 6, A2 at the paper's scale (BEVFusion LC, 1 sweep, 128 x 352): masked inputs, colour reconstruction only.
_base_ = ["../nsmae_bevfusion-swint_1sweep-128x352_pretrain_nuscenes.py"]
model = dict(render_heads=dict(bev=None), losses=dict(depth_per=None, depth_bev=None))
# Colour is the only supervised target and DepthMetric scores depth, so no metric of the objective is validated:
# no best-checkpoint selection and no early stopping (the full 50 epochs; latest.pth is exported). The rendered
# perspective depth is still reported (unsupervised here).
val_evaluator = dict(views=["per"])
checkpoint = dict(save_best=None)
early_stopping = None

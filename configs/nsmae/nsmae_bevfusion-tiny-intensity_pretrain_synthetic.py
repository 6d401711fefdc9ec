# The tiny BEVFusion NS-MAE pre-training with a fourth modality: lidar intensity rendered along the perspective
# rays (a fourth radiance channel after colour) and along the BEV rays (one radiance channel), against the
# intensity of the point that gives each depth target (MakeDepthTargets(intensity=True); docs/method.md,
# "Reconstruction losses"). Eq. 3 with five terms: colour, D^PER, D^BEV, I^PER, I^BEV.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(
    render_heads=dict(per=dict(out_channels=4), bev=dict(out_channels=1)),
    losses=dict(
        intensity_per=dict(type="ReconstructionLoss", p=1, weight=1.0, target=dict(type="IntensityTarget", view="per")),
        intensity_bev=dict(type="ReconstructionLoss", p=1, weight=1.0, target=dict(type="IntensityTarget", view="bev")),
    ),
)
# Intensity targets in [0, 1]: mapped from the infos' metainfo.intensity_range (nuScenes 0-255, synthetic 0-1).
train_pipeline = [dict(s, intensity=True) if s["type"] == "MakeDepthTargets" else s
                  for s in train_pipeline]
test_pipeline = [dict(s, intensity=True) if s["type"] == "MakeDepthTargets" else s
                 for s in test_pipeline]
train_dataloader = dict(dataset=dict(pipeline=train_pipeline))
val_dataloader = dict(dataset=dict(pipeline=test_pipeline))
test_dataloader = val_dataloader

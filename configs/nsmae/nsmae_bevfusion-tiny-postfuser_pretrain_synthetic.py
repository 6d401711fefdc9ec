# The tiny BEVFusion NS-MAE pre-training with BEV depth rendered from the FUSER's output instead of the
# paper's concatenated branch embeddings: D^BEV then also trains the ConvFuser, and the exported embedding
# carries the fuser's pre-trained weights. Kept to measure what that deviation changes.
_base_ = ["./nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(bev_input="fused", render_heads=dict(bev=dict(in_channels=64)))

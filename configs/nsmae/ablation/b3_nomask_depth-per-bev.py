# Table 6, B3: no masking, D^PER + D^BEV.
# "No masking" is of the images and voxels; the depth-aware LSS's lidar depth input stays 90 % masked in every
# row, since those points are the D^PER targets (unmasked, the camera branch would be handed them).
_base_ = ["../nsmae_bevfusion-tiny_pretrain_synthetic.py"]
model = dict(maskers=dict(img=None, voxel=None), losses=dict(color=None))

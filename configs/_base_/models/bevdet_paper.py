# BEVDet at the paper's size on nuScenes (BEVDet-Tiny's recipe on 256 x 704): the BEVFusion camera branch
# (Swin-T + GeneralizedLSSFPN + LSS, 80 x 180 x 180) as the embedding, a SECOND + SECONDFPN BEV encoder and
# CenterHead with the six task groups.
_base_ = ["./centerpoint_paper.py"]
model = dict(
    type="BEVDet",
    # Camera only: no lidar branch, no fuser, and an LSS without the lidar depth input.
    embedding=dict(_delete_=True, **{k: dict(v, depth_input=False) if k == "view_transform" else v
                                     for k, v in embedding.items() if not k.startswith("pts_") and k != "fuser"}),
    decoder=dict(backbone=dict(in_channels=camera_channels)),
)

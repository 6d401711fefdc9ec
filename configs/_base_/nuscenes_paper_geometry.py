# The paper's nuScenes geometry, shared by the paper-size model bases (bevfusion_paper.py and those built on
# it) and the nuScenes dataset base (datasets/nuscenes_paper.py), each of which inherits this file. The runner
# hands `geometry` and `class_names` to the dataset's steps, the model's parts and the metrics
# (docs/conventions.md, "Grids"): 1440 x 1440 x 40 voxels, 180 x 180 BEV cells at stride 8, map layers on
# [-50, 50] m at 0.5 m (200 x 200).
geometry = dict(point_cloud_range=[-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], voxel_size=[0.075, 0.075, 0.2],
                map_range=[-50.0, -50.0, 50.0, 50.0], map_resolution=0.5)
class_names = ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
               "pedestrian", "traffic_cone"]
image_size = [256, 704]  # (H, W) after ImageAug3D (nuScenes 1600 x 900 resized by 0.48, cropped)
dbound = [1.0, 60.0, 0.5]  # 118 depth bins of 0.5 m (bin i covers [1 + 0.5 i, 1.5 + 0.5 i) m)
image_stride = 8  # the neck's first (finest) map, the one LSS lifts: 32 x 88
bev_stride = 8  # lidar voxels per BEV cell: the sparse encoder's output stride in x and y
lss_downsample = 2  # LSS splats on cells of bev_stride / lss_downsample voxels (0.3 m), then downsamples

# Detection / map evaluation on the tiny synthetic grid. The tiny detectors see +-32 m, so the nuScenes
# class ranges (50 / 40 / 30 m ego distance) are capped at 32 m: a GT box the model cannot see is not
# scored (the nuScenes definition is otherwise unchanged). Map IoU on the geometry's map grid (the heads').
_class_range = dict(car=32, truck=32, bus=32, trailer=32, construction_vehicle=32, pedestrian=32, motorcycle=32,
                    bicycle=32, traffic_cone=30, barrier=30)
nusc_metric = dict(type="NuScenesMetric", config=dict(class_range=_class_range))
map_metric = dict(type="BEVSegMetric")

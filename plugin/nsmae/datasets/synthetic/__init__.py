"""The procedural multi-camera + lidar driving world: nsmae's embedded default dataset (generator side).

A scene is a road network on a flat ground plane (lanes, lane markings, crossings,
stop lines, sidewalks, car parks, buildings, trees) with the ten nuScenes object
classes placed consistently with the map and moving at constant velocity. The
sensors (a nuScenes-like six-camera rig and a 32-beam spinning lidar) see it by
vectorised ray casting, with the same occlusion in both. The dataset is written
in the nsmae info format (``docs/dataset_format.md``)::

    from nsmae.datasets.synthetic import SyntheticConfig, generate_dataset
    generate_dataset("data/synthetic", SyntheticConfig(scenes=20, frames_per_scene=20), workers=2)

Modules: :mod:`.world` (roads, car parks, scenery, map layers, ground materials),
:mod:`.objects` (labelled objects and their motion), :mod:`.sensors` (camera and
lidar ray casting), :mod:`.textures` (procedural surface colours), :mod:`.writer`
(frames, files, infos), :mod:`.preview` (a quick look at a frame).
"""

from nsmae.datasets.synthetic.geometry import Solids
from nsmae.datasets.synthetic.objects import ATTRIBUTE_NAMES, MEAN_SIZES, ActorConfig, Actors, generate_actors
from nsmae.datasets.synthetic.sensors import (
    HIT_GROUND,
    HIT_SKY,
    NUSCENES_RIG,
    Camera,
    CameraSpec,
    LidarSpec,
    make_rig,
    render_camera,
    scan_lidar,
)
from nsmae.datasets.synthetic.world import (
    CarPark,
    EgoRoute,
    Lighting,
    Road,
    World,
    WorldConfig,
    generate_world,
)
from nsmae.datasets.synthetic.writer import (
    Scene,
    SyntheticConfig,
    build_scene,
    generate_dataset,
    render_frame,
)

__all__ = [
    "Solids", "Actors", "ActorConfig", "ATTRIBUTE_NAMES", "MEAN_SIZES", "generate_actors",
    "Camera", "CameraSpec", "NUSCENES_RIG", "LidarSpec", "make_rig", "render_camera", "scan_lidar",
    "HIT_SKY", "HIT_GROUND",
    "Road", "CarPark", "Lighting", "World", "WorldConfig", "EgoRoute", "generate_world",
    "Scene", "SyntheticConfig", "build_scene", "render_frame", "generate_dataset",
]

"""The class, attribute, map-layer and camera lists: one copy each (docs/conventions.md, "Classes and map layers").

A detection label is an index into the detector's ``classes``; the runner refuses a dataset, a model and
a metric whose class lists differ (:func:`check_same_classes`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from nsmae.errors import ConfigError

#: The ten nuScenes detection classes; a box's label is its index here.
CLASSES = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
#: The six nuScenes BEV map layers, in channel order.
MAP_LAYERS = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
#: nuScenes attribute names (the order is the index the synthetic generator and the infos use); a box of a
#: class with no attribute (barrier, traffic_cone) has the empty attribute "".
ATTRIBUTES = (
    "vehicle.moving", "vehicle.parked", "vehicle.stopped",
    "cycle.with_rider", "cycle.without_rider",
    "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down",
)
#: mmdetection3d's default attribute per class (its ``NuScenesDataset.DefaultAttribute``).
DEFAULT_ATTRIBUTE = {
    "car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
    "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "", "traffic_cone": "",
}
#: KITTI classes.
KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist")

#: One RGB colour (0-255) per class, for every drawing of boxes (previews, MCAP scene updates and markers).
CLASS_COLOURS = {
    "car": (40, 160, 255), "truck": (255, 120, 40), "construction_vehicle": (255, 200, 0), "bus": (200, 60, 200),
    "trailer": (60, 110, 150), "barrier": (220, 220, 220), "motorcycle": (80, 255, 80), "bicycle": (180, 255, 0),
    "pedestrian": (255, 60, 60), "traffic_cone": (255, 140, 0),
    "Car": (40, 160, 255), "Pedestrian": (255, 60, 60), "Cyclist": (180, 255, 0),
}
#: The nuScenes camera rig, in the order cameras are stacked (N axis).
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def check_same_classes(lists: Mapping[str, Sequence[str] | None]) -> tuple[str, ...] | None:
    """The one class list that every named part agrees on; a :class:`ConfigError` naming the parts otherwise.

    ``lists`` maps a part's name ("model", "train_dataloader.dataset", "val_evaluator") to its classes;
    parts with None (no class list: a map-only model, a depth metric) are skipped.
    """
    given = {k: tuple(v) for k, v in lists.items() if v is not None}
    if not given:
        return None
    first_name, first = next(iter(given.items()))
    for name, classes in given.items():
        if classes != first:
            raise ConfigError(
                f"the class lists differ: {first_name} has {list(first)} but {name} has {list(classes)}; "
                f"labels index the list, so they must be the same list in the same order (set class_names "
                f"once in the dataset base config)"
            )
    return first


def require_classes(classes: Sequence[str] | None, who: str) -> tuple[str, ...]:
    """``classes`` as a tuple of names; a :class:`ConfigError` that says where they come from when missing."""
    if classes is None:
        raise ConfigError(
            f"{who} needs its class list: set class_names = [...] in the config (the runner and nsmae.apis hand "
            f"it to the dataset, the model's heads and the metrics), or pass classes=[...] when building it alone"
        )
    if isinstance(classes, str) or not all(isinstance(c, str) and c for c in classes):
        raise ConfigError(f"{who}: classes must be a list of class names, got {classes!r}")
    out = tuple(classes)
    if len(set(out)) != len(out):
        raise ConfigError(f"{who}: classes has repeated names: {list(out)}")
    return out

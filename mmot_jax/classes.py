"""Class lists and per-class constants of the datasets (nuScenes tracking, KITTI)."""

from __future__ import annotations

from mmot_jax.errors import InputError

# Order of the nuscenes-devkit's TRACKING_NAMES: the class index used in every array.
NUSCENES_CLASSES: tuple[str, ...] = (
    "bicycle",
    "bus",
    "car",
    "motorcycle",
    "pedestrian",
    "trailer",
    "truck",
)

# tracking_nips_2019 class ranges (metres, BEV distance to the ego vehicle).
NUSCENES_CLASS_RANGE: dict[str, float] = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
}

KITTI_CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
# PointRCNN type_id column -> class name.
KITTI_TYPE_ID: dict[int, str] = {1: "Pedestrian", 2: "Car", 3: "Cyclist"}
# Every object type of the KITTI tracking labels (the sitting person is spelled "Person" in the
# label_02 files, "Person_sitting" in the object benchmark) and of result files; anything else is an
# input error, never a silently skipped row.
KITTI_LABEL_TYPES: tuple[str, ...] = (
    "Car", "Van", "Truck", "Pedestrian", "Person", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare",
)
KITTI_DONTCARE = "DontCare"


def class_index(names: tuple[str, ...], name: str, where: str) -> int:
    """Index of ``name`` in ``names``; a clear error naming ``where`` otherwise."""
    try:
        return names.index(name)
    except ValueError:
        raise InputError(f"{where}: unknown class name {name!r}; expected one of {list(names)}") from None

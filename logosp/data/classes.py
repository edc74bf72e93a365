"""Class tables of the evaluated classes, per dataset.

Each table is a tuple of names; the index is the class id stored in ``Scene.labels``
(``-1`` = ignore). Mappings from the datasets' own ids live with their readers.
"""

from __future__ import annotations


__all__ = [
    "SCANNET_CLASSES",
    "SCANNET_NYU40_IDS",
    "S3DIS_CLASSES",
    "NUSCENES_CLASSES",
    "SEMANTICKITTI_CLASSES",
    "DEMO_CLASSES",
    "class_names",
]

#: The 20 evaluated ScanNet classes, in the benchmark's order.
SCANNET_CLASSES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain",
    "toilet", "sink", "bathtub", "otherfurniture",
)
#: NYU40 id of each evaluated ScanNet class (same order as ``SCANNET_CLASSES``).
SCANNET_NYU40_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)

#: The 12 evaluated S3DIS classes; ``clutter`` is read as ignore (-1), as GrowSP and LogoSP do.
S3DIS_CLASSES = (
    "ceiling", "floor", "wall", "beam", "column", "window", "door", "table", "chair",
    "sofa", "bookcase", "board",
)

#: The 16 nuScenes lidarseg classes.
NUSCENES_CLASSES = (
    "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk",
    "terrain", "manmade", "vegetation",
)

#: The 19 SemanticKITTI classes after the official ``learning_map`` (learning id 1..19 -> 0..18).
SEMANTICKITTI_CLASSES = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)

#: The embedded demo dataset's classes (``logosp.data.synthetic``); clutter objects are -1.
DEMO_CLASSES = (
    "wall", "floor", "ceiling", "table", "chair", "bed", "sofa", "cabinet", "door",
    "window", "bookshelf", "picture",
)


def class_names(dataset: str) -> tuple:
    """The evaluated class names of a registered dataset (:mod:`logosp.data.registry`).

    Raises
    ------
    ConfigError
        Unknown dataset, or one whose class count is the user's (your own scans).
    """
    from logosp.data.registry import get_dataset

    return get_dataset(dataset).class_names()

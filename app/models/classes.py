"""Class sets of the built-in networks and the maps between them (data, no code paths)."""

from __future__ import annotations

CAMVID_CLASSES: tuple[str, ...] = (
    "sky",
    "building",
    "pole",
    "road",
    "pavement",
    "tree",
    "sign_symbol",
    "fence",
    "car",
    "pedestrian",
    "bicyclist",
    "void",
)
CAMVID_ROAD = 3
CAMVID_VOID = 11

CITYSCAPES_CLASSES: tuple[str, ...] = (
    "road",
    "sidewalk",
    "building",
    "wall",
    "fence",
    "pole",
    "traffic_light",
    "traffic_sign",
    "vegetation",
    "terrain",
    "sky",
    "person",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
    "background",
)
CITYSCAPES_ROAD = 0
CITYSCAPES_SKY = 10
CITYSCAPES_BACKGROUND = 19

#: Cityscapes trainId -> CamVid id (the assets README's evaluation mapping; background -> void).
CITYSCAPES_TO_CAMVID: tuple[int, ...] = (
    3,
    4,
    1,
    1,
    7,
    2,
    6,
    6,
    5,
    5,
    0,
    9,
    10,
    8,
    8,
    8,
    8,
    10,
    10,
    11,
)

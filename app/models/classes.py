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

#: Cityscapes trainId -> Cityscapes labelId, the encoding of gtFine ``*_labelIds.png`` and of KITTI's
#: semantic labels; background -> 0 (unlabeled). The labelIds no class maps to (1-6, 9, 10, 14-16, 18, 29,
#: 30: ego vehicle, parking, rail track, guard rail, ...) are those Cityscapes leaves out of its evaluation,
#: and the evaluation counts them as void.
CITYSCAPES_TO_LABEL_IDS: tuple[int, ...] = (7, 8, 11, 12, 13, 17, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 31, 32, 33, 0)

#: Cityscapes trainIds as label values (the networks' own classes, 255 = ignore): BDD100K's encoding too.
CITYSCAPES_TO_TRAIN_IDS: tuple[int, ...] = (*range(19), 255)

#: CamVid id -> Cityscapes labelId. Road, pavement (sidewalk), building, sky and the rest map one to one
#: in name, so the road IoU is exact; CamVid's merged classes (car for every vehicle, sign_symbol for signs
#: and lights, bicyclist for rider and bicycle) score against one Cityscapes class each, so their IoU reads low.
CAMVID_TO_LABEL_IDS: tuple[int, ...] = (23, 11, 17, 7, 8, 21, 20, 13, 26, 24, 25, 0)

#: CamVid id -> Cityscapes trainId (255 = ignore), by the same correspondence.
CAMVID_TO_TRAIN_IDS: tuple[int, ...] = (10, 2, 5, 0, 1, 8, 7, 4, 13, 11, 12, 255)

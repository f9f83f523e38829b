"""Another camera, simulated on labelled frames: what a fleet's own camera changes, image and label alike.

A stand-in for deploying on a camera the references never saw (research/NOTES.md section 12 declares
the protocol that uses it). Each change is applied to the query frame and its label before any
condition, and the references are left as they were:

- **wide**: a 3.3:1 band of the full width, centred on the middle row (a wide automotive camera, 1242x375
  is 3.31:1, whose horizon sits near the middle of the frame).
- **narrow**: the centred 2/3 of each side, enlarged back to the frame's size (a longer lens: a narrower
  field of view at the same resolution).
- **half**, **double**: the frame at half and at twice its resolution.
- **colour**: another white balance (red x 1.15, blue x 0.85) and gamma (1.4, darker mid-tones), the way
  another sensor and pipeline render the same light.
- **mirror**: left and right swapped (a camera mounted for the other side of the road, or another country's
  traffic).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from app import imaging
from app.errors import UserError
from app.evaluation.conditions import apply_condition

Frame = tuple[NDArray[np.uint8], NDArray[np.int64]]

WIDE_ASPECT = 3.3
NARROW_SHARE = 2 / 3
COLOUR_GAINS = (1.15, 1.0, 0.85)
COLOUR_GAMMA = 1.4


class CameraError(UserError):
    code = "bad_camera"


def _resize(img: NDArray[np.uint8], label: NDArray[np.int64], h: int, w: int) -> Frame:
    """Image bilinear, label nearest (a label is never averaged)."""
    im = np.asarray(Image.fromarray(img).resize((w, h), Image.Resampling.BILINEAR))
    lab = np.asarray(Image.fromarray(np.asarray(label, np.int32)).resize((w, h), Image.Resampling.NEAREST))
    return im.astype(np.uint8), lab.astype(np.int64)


def _wide(img: NDArray[np.uint8], label: NDArray[np.int64]) -> Frame:
    h, w = label.shape
    rows = min(h, round(w / WIDE_ASPECT))
    top = (h - rows) // 2
    return np.ascontiguousarray(img[top : top + rows]), np.ascontiguousarray(label[top : top + rows])


def _narrow(img: NDArray[np.uint8], label: NDArray[np.int64]) -> Frame:
    h, w = label.shape
    ch, cw = round(h * NARROW_SHARE), round(w * NARROW_SHARE)
    top, left = (h - ch) // 2, (w - cw) // 2
    return _resize(np.ascontiguousarray(img[top : top + ch, left : left + cw]), label[top : top + ch, left : left + cw],
                   h, w)  # fmt: skip


def _colour(img: NDArray[np.uint8], label: NDArray[np.int64]) -> Frame:
    x = img.astype(np.float32) / 255.0 * np.asarray(COLOUR_GAINS, np.float32)
    out = np.clip(x, 0.0, 1.0) ** np.float32(COLOUR_GAMMA)
    return np.rint(out * 255.0).astype(np.uint8), label


CAMERAS: dict[str, Callable[[NDArray[np.uint8], NDArray[np.int64]], Frame]] = {
    "none": lambda img, label: (img, label),
    "wide": _wide,
    "narrow": _narrow,
    "half": lambda img, label: _resize(img, label, label.shape[0] // 2, label.shape[1] // 2),
    "double": lambda img, label: _resize(img, label, label.shape[0] * 2, label.shape[1] * 2),
    "colour": _colour,
    "mirror": lambda img, label: (np.ascontiguousarray(img[:, ::-1]), np.ascontiguousarray(label[:, ::-1])),
}


def apply_camera(img: NDArray[np.uint8], label: NDArray[np.int64], camera: str) -> Frame:
    """The frame and its label as ``camera`` would have taken them (module docstring)."""
    try:
        change = CAMERAS[camera]
    except KeyError:
        raise CameraError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}") from None
    if img.shape[:2] != label.shape:
        raise CameraError(f"the image is {img.shape[:2]}, its label {label.shape}")
    return change(img, label)


def query_frame(image: Path, label: Path, name: str, camera: str = "none", condition: str = "none",
                severity: int = 3, seed: int = 0) -> Frame:  # fmt: skip
    """A labelled query as the evaluation sees it: through ``camera``, then in ``condition``."""
    img, truth = imaging.decode(image), imaging.load_label(label)
    if truth.shape != img.shape[:2]:
        raise CameraError(f"label {label} is {truth.shape}, its image {img.shape[:2]}")
    img, truth = apply_camera(img, truth, camera)
    return apply_condition(img, condition, severity, seed, name), truth

"""Synthetic adverse conditions for evaluation, deterministic for a seed.

Fog and snow come from ``imagecorruptions`` (Michaelis et al., 2019, the corruption suite used by
published robustness benchmarks of segmentation), patched here for NumPy 2 and current
scikit-image, and so do six more that a camera on the road meets, kept for held-out checks (the
default method was designed on the first four conditions only): ``frost`` (ice on the lens or the
windscreen), ``spatter`` (water and mud splashes), ``motion_blur`` (speed, long exposures),
``gaussian_noise`` (sensor noise), ``contrast`` (haze, overcast light) and ``jpeg_compression`` (a
camera's or an uplink's encoder; JPEG quality 25, 18, 15, 10, 7 by severity); and five more held out
longer still (added after the others had been looked at): ``pixelate`` (a low-resolution stream),
``defocus_blur`` (a lens out of focus), ``elastic_transform`` (local warping: a wet or warped
windscreen), ``brightness`` (over-exposure, low sun) and ``zoom_blur`` (fast forward motion). Four
more were added after those had been looked at: ``shot_noise`` (photon noise in poor light),
``speckle_noise`` (multiplicative sensor noise), ``saturate`` (an over-saturating colour pipeline) and
``gaussian_blur`` (a soft lens or a dirty windscreen). ``glass_blur`` (frosted or textured glass) is
offered too, but it is slow: its pixel-swapping loop takes about 3 s for a 480x360 frame here.
``impulse_noise`` is left out, because the library draws it from an unseeded generator. Their
parameters per severity are the library's. That library has no night and no rain, so those two are
written here:

- **night**: exposure cut and a gamma curve (low light), a cool colour cast (sodium-free street
  light and the camera's white balance), then shot (Poisson) and read (Gaussian) sensor noise.
  and the camera's gain brightening what is left, noise included. Severity s in 1..5: exposure
  0.6 - 0.08 s, gamma 1.2 + 0.15 s, gain 2, photons per unit 120 / s, read noise 0.006 s.
- **rain**: seeded streaks (density 350 s per megapixel, length 12 + 4 s px, slanted 15 degrees),
  drawn semi-transparent and blurred, over a darkened (1 - 0.05 s), slightly blurred frame.
"""

from __future__ import annotations

import sys
import types
import zlib
from collections.abc import Callable
from importlib import resources

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFilter

from app.errors import UserError

#: From imagecorruptions, under the library's names.
LIBRARY_CONDITIONS = (
    "fog", "snow", "frost", "spatter", "motion_blur", "gaussian_noise", "contrast", "jpeg_compression",
    "pixelate", "defocus_blur", "elastic_transform", "brightness", "zoom_blur",
    "shot_noise", "speckle_noise", "saturate", "gaussian_blur", "glass_blur",
)  # fmt: skip
CONDITIONS = ("none", "night", "fog", "snow", "rain", *LIBRARY_CONDITIONS[2:])
#: Conditions that draw nothing at random: the same bytes whatever the seed.
UNSEEDED = ("none", "contrast", "jpeg_compression", "pixelate", "defocus_blur", "brightness", "zoom_blur", "saturate",
            "gaussian_blur")  # fmt: skip
SEVERITIES = (1, 2, 3, 4, 5)


class ConditionError(UserError):
    code = "bad_condition"


def _imagecorruptions() -> Callable[..., NDArray[np.uint8]]:
    """Import imagecorruptions with the small fixes it needs on current NumPy / scikit-image."""
    if "pkg_resources" not in sys.modules:
        try:
            import pkg_resources  # noqa: F401
        except ImportError:  # setuptools >= 81 dropped it; the library only needs resource_filename
            shim = types.ModuleType("pkg_resources")
            shim.resource_filename = lambda pkg, name: str(resources.files(pkg.split(".")[0]) / name)  # type: ignore[attr-defined]
            sys.modules["pkg_resources"] = shim
    if not hasattr(np, "float_"):
        np.float_ = np.float64  # type: ignore[attr-defined]  # removed in NumPy 2; used by its fog
    try:
        from imagecorruptions import corruptions
    except ImportError as e:
        raise ConditionError(
            f"{', '.join(LIBRARY_CONDITIONS)} need imagecorruptions: pip install 'simplace[eval]'"
        ) from e
    gaussian = corruptions.gaussian
    if not getattr(gaussian, "_simplace_patched", False):

        def patched(
            image: NDArray[np.floating], *args: object, multichannel: bool | None = None, **kw: object
        ) -> object:
            if multichannel:
                kw.setdefault("channel_axis", -1)
            return gaussian(image, *args, **kw)

        patched._simplace_patched = True  # type: ignore[attr-defined]
        corruptions.gaussian = patched
    from imagecorruptions import corrupt

    return corrupt


def _night(img: NDArray[np.uint8], s: int, rng: np.random.Generator) -> NDArray[np.uint8]:
    x = img.astype(np.float64) / 255.0
    x = (x * (0.6 - 0.08 * s)) ** (1.2 + 0.15 * s)
    x = x * np.array([0.85, 0.95, 1.15])  # cool cast
    photons = 120.0 / s
    x = rng.poisson(np.clip(x, 0, 1) * photons * 255.0) / (photons * 255.0)
    x = x + rng.normal(0.0, 0.006 * s, size=x.shape)
    # the camera's auto-exposure brightens what is left, noise included
    x = x * 2.0
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _rain(img: NDArray[np.uint8], s: int, rng: np.random.Generator) -> NDArray[np.uint8]:
    h, w = img.shape[:2]
    base = Image.fromarray((img.astype(np.float64) * (1 - 0.05 * s)).astype(np.uint8)).filter(
        ImageFilter.GaussianBlur(0.4 + 0.2 * s)
    )
    layer = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(layer)
    n = int(350 * s * h * w / 1e6)
    length = 12 + 4 * s
    dx, dy = length * np.sin(np.radians(15)), length * np.cos(np.radians(15))
    xs = rng.uniform(-dx, w, n)
    ys = rng.uniform(-dy, h, n)
    for x0, y0 in zip(xs, ys, strict=True):
        draw.line([(x0, y0), (x0 + dx, y0 + dy)], fill=int(rng.integers(150, 230)), width=1)
    streaks = np.asarray(layer.filter(ImageFilter.GaussianBlur(0.7)), dtype=np.float64)[..., None] / 255.0
    out = np.asarray(base, dtype=np.float64) * (1 - 0.6 * streaks) + 220.0 * 0.6 * streaks
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def image_seed(seed: int, name: str) -> int:
    """A per-image seed from the run's seed and the image's name (stable across runs and machines)."""
    return (zlib.crc32(name.encode()) ^ (seed * 0x9E3779B1)) & 0x7FFFFFFF


def require(condition: str, severity: int = 3) -> None:
    """Refuse, before any frame is rendered, a condition that cannot be here: an unknown name, a severity out of
    range, or a library condition without its library."""
    parts = condition.split("+")
    for part in parts:
        if part not in CONDITIONS:
            raise ConditionError(f"unknown condition {part!r}; choose one of {', '.join(CONDITIONS)}")
    if severity not in SEVERITIES:
        raise ConditionError(f"severity must be 1..5, got {severity}")
    if any(part in LIBRARY_CONDITIONS for part in parts):
        _imagecorruptions()


def apply_condition(
    img: NDArray[np.uint8], condition: str, severity: int = 3, seed: int = 0, name: str = ""
) -> NDArray[np.uint8]:
    """The image as seen in ``condition`` at ``severity`` (1..5); the same inputs give the same bytes.

    ``a+b`` combines two conditions, each at ``severity``, in that order (``night+rain``: rain at night)."""
    if "+" in condition:
        for part in condition.split("+"):
            img = apply_condition(img, part, severity, seed, f"{name}+{part}")
        return img
    if condition not in CONDITIONS:
        raise ConditionError(f"unknown condition {condition!r}; choose one of {', '.join(CONDITIONS)}")
    if severity not in SEVERITIES:
        raise ConditionError(f"severity must be 1..5, got {severity}")
    if condition == "none":
        return img
    s = image_seed(seed, name)
    if condition == "night":
        return _night(img, severity, np.random.default_rng(s))
    if condition == "rain":
        return _rain(img, severity, np.random.default_rng(s))
    corrupt = _imagecorruptions()
    state = np.random.get_state()
    np.random.seed(s)  # the library draws from NumPy's global generator
    try:
        out = corrupt(np.ascontiguousarray(img), corruption_name=condition, severity=severity)
    finally:
        np.random.set_state(state)
    out = np.asarray(out)
    if out.shape != img.shape:  # the library may return a resized copy for some sizes
        out = np.asarray(Image.fromarray(np.uint8(out)).resize((img.shape[1], img.shape[0])))
    return np.clip(out, 0, 255).astype(np.uint8)

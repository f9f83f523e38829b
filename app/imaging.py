"""Decoding images from files or bytes into (H, W, 3) uint8 RGB, with limits; writing masks and overlays."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageOps, UnidentifiedImageError

from app.errors import UserError

#: Default limit on decoded pixels (a decompression bomb is refused before it is decoded).
MAX_PIXELS = 40_000_000
#: Default largest image analysed at its own size: 4x the largest built-in network's input (1024x512),
#: above any camera frame the networks gain from, and a bound on each request's memory (REPORT.md).
WORK_PIXELS = 2_097_152
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Overlay colour of the road mask (RGB) and its opacity.
ROAD_COLOUR = (255, 0, 180)
OVERLAY_ALPHA = 0.45


#: The EXIF tag that says how the camera was held.
ORIENTATION_TAG = 0x0112
#: Leading bytes of the formats a client is likely to send: data that starts so but fails is corrupt.
_SIGNATURES = (
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"\xff\xd8\xff", "JPEG"),
    (b"GIF8", "GIF"),
    (b"RIFF", "WEBP"),
    (b"BM", "BMP"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
)


class ImageError(UserError, ValueError):
    """An image could not be used. ``code`` names the kind for callers that map it to a status."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def decode(
    data: bytes | Path | str,
    max_pixels: int = MAX_PIXELS,
    min_side: int = 1,
    formats: tuple[str, ...] | None = None,
) -> NDArray[np.uint8]:
    """Decode to RGB at the image's own size, honouring EXIF orientation; the first frame of an animation.

    Raises:
        ImageError: code ``unsupported_format`` (not an image / format not accepted), ``too_many_pixels``,
            ``too_small`` or ``corrupt`` (truncated or undecodable data).
    """
    return decode_within(data, None, max_pixels, min_side, formats)[0]


def decode_within(
    data: bytes | Path | str,
    work_pixels: int | None,
    max_pixels: int = MAX_PIXELS,
    min_side: int = 1,
    formats: tuple[str, ...] | None = None,
) -> tuple[NDArray[np.uint8], tuple[int, int]]:
    """Decode to RGB of at most ``work_pixels`` pixels (None: any size up to ``max_pixels``); also the
    image's own (height, width) after EXIF orientation.

    A larger image is shrunk while it is decoded: a JPEG by its decoder's own scaling (it never exists at
    full size), any other format before it is widened to RGB, so a 1-bit PNG costs one byte per pixel,
    not seven. ``formats`` restricts the decoders Pillow tries, not only the formats accepted after.

    Raises:
        ImageError: as ``decode``.
    """
    src: io.BytesIO | Path = io.BytesIO(data) if isinstance(data, bytes) else Path(data)
    if isinstance(data, bytes) and not data:
        raise ImageError("corrupt", "the body is empty: send the image's bytes (PNG or JPEG)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limit below decides
            img = Image.open(src, formats=formats)
    except Image.DecompressionBombError as e:
        raise ImageError("too_many_pixels", f"image declares too many pixels: {e}") from e
    except (UnidentifiedImageError, OSError) as e:
        raise _unopened(data, formats) from e
    with img:
        fmt = (img.format or "").upper()
        w, h = img.size
        if w * h > max_pixels:
            raise ImageError("too_many_pixels", f"image is {w}x{h} = {w * h} pixels; the limit is {max_pixels}")
        if min(w, h) < min_side:
            raise ImageError("too_small", f"image is {w}x{h}; both sides must be at least {min_side} pixels")
        draft = None if work_pixels is None else fit_size(h, w, work_pixels)
        try:
            img.seek(0)
            if draft is not None and fmt == "JPEG":
                img.draft("RGB", (draft[1], draft[0]))  # the decoder's 1/2..1/8 scaling, at least that size
            img.load()
            turned = img.getexif().get(ORIENTATION_TAG) in (5, 6, 7, 8)  # the EXIF turns it by 90 degrees
            size = (w, h) if turned else (h, w)  # (height, width) as the viewer sees it
            oriented = ImageOps.exif_transpose(img) or img
            target = None if work_pixels is None else fit_size(size[0], size[1], work_pixels)
            if target is not None:
                oriented = _shrink(oriented, *target)
            rgb = _to_rgb(oriented)
        except (OSError, ValueError, SyntaxError) as e:
            raise ImageError("corrupt", f"the {fmt or 'image'} data is truncated or corrupt: {e}") from e
    return rgb, size


def _unopened(data: bytes | Path | str, formats: tuple[str, ...] | None) -> ImageError:
    """Why Pillow could not open the data: corrupt if it starts like an accepted format, else not accepted."""
    if isinstance(data, bytes):
        head = data[:8]
    else:
        with Path(data).open("rb") as f:
            head = f.read(8)
    kind = next((name for sig, name in _SIGNATURES if head.startswith(sig)), None)
    if kind is not None and (formats is None or kind in formats):
        return ImageError("corrupt", "the image data is truncated or corrupt: send the whole file")
    if kind is not None:
        return ImageError("unsupported_format", f"format {kind} is not accepted; send {', '.join(formats or ())}")
    accepted = ", ".join(formats) if formats else "PNG or JPEG"
    return ImageError("unsupported_format", f"the data is not an image Pillow can read (send {accepted})")


def fit_size(h: int, w: int, max_pixels: int) -> tuple[int, int] | None:
    """(h', w') of the same aspect with at most ``max_pixels`` pixels, or None where (h, w) fits already."""
    if h * w <= max_pixels:
        return None
    scale = (max_pixels / (h * w)) ** 0.5
    return max(1, int(h * scale)), max(1, int(w * scale))


def _shrink(img: Image.Image, h: int, w: int) -> Image.Image:
    """Resize (antialiased) in the image's own mode where Pillow can, so the pixels are widened only after."""
    if img.mode == "1":
        img = img.convert("L")
    elif img.mode == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    elif img.mode == "CMYK":
        img = img.convert("RGB")
    if img.size == (w, h):
        return img
    # reducing_gap: a box reduction by whole factors first, then bilinear (Pillow has none for 16-bit modes)
    gap = None if img.mode.startswith("I;16") else 2.0
    return img.resize((w, h), Image.Resampling.BILINEAR, reducing_gap=gap)


def thumbnail(image: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    """A small copy of a frame at ``size`` (H, W), as an index keeps its references' (bilinear)."""
    h, w = size
    return np.asarray(Image.fromarray(image).resize((w, h), Image.Resampling.BILINEAR), dtype=np.uint8)


def resize_mask(mask: NDArray[np.bool_], h: int, w: int) -> NDArray[np.bool_]:
    """(h0, w0) bool -> (h, w) bool by nearest neighbour (pixel centres): the mask of a shrunk analysis."""
    mh, mw = mask.shape
    if (mh, mw) == (h, w):
        return mask
    yi = np.minimum(((np.arange(h) + 0.5) * mh / h).astype(np.int64), mh - 1)
    xi = np.minimum(((np.arange(w) + 0.5) * mw / w).astype(np.int64), mw - 1)
    return np.ascontiguousarray(mask[yi][:, xi])


def check_readable(path: Path | str) -> tuple[int, int]:
    """(width, height) of an image file whose data is whole, decoding no more of it than the format needs.

    PNG: every chunk's CRC is checked (Pillow's ``verify``), which finds a truncated or damaged file
    without inflating its pixels (0.1 ms against 5 ms for a 480x360 frame). JPEG: decoded at 1/8 scale,
    which still reads every entropy-coded segment, so truncation is found. Other formats: a full decode.

    Raises:
        ImageError: ``unsupported_format`` (not an image Pillow reads) or ``corrupt``.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                w, h = img.size
                if img.format == "PNG":
                    img.verify()
                else:
                    if img.format == "JPEG":
                        img.draft("RGB", (max(1, w // 8), max(1, h // 8)))
                    img.load()
    except UnidentifiedImageError as e:
        raise ImageError("unsupported_format", "the file is not an image Pillow can read (PNG or JPEG)") from e
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise ImageError("corrupt", f"the image data is truncated or corrupt: {e}") from e
    return w, h


def _to_rgb(img: Image.Image) -> NDArray[np.uint8]:
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(img, dtype=np.float64)
        peak = 65535.0 if a.max() > 255 else 255.0
        g = np.clip(a / peak * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
    if img.mode == "F":
        a = np.asarray(img, dtype=np.float64)
        g = np.clip(a * (255.0 if a.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA")
        bg = Image.new("RGBA", img.size, (0, 0, 0, 255))
        img = Image.alpha_composite(bg, img)
    return np.ascontiguousarray(np.asarray(img.convert("RGB"), dtype=np.uint8))


def load_label(path: Path | str) -> NDArray[np.int64]:
    """A single-channel label PNG -> (H, W) int64 class ids."""
    with Image.open(path) as im:
        if im.mode not in ("L", "P", "I", "I;16"):
            raise ImageError(
                "unsupported_format", f"label {path} has mode {im.mode}; expected one channel of class ids"
            )
        return np.asarray(im, dtype=np.int64)


#: A dataset's own names for an image's labels, by the label map that reads them: (the image stem's ending,
#: the label file's ending in its place). Cityscapes names an image x_leftImg8bit.png and its labels
#: x_gtFine_labelIds.png (x_gtFine_labelTrainIds.png once converted to trainIds), in the same city folder.
LABEL_NAMES: dict[str, tuple[str, str]] = {
    "cityscapes": ("_leftImg8bit", "_gtFine_labelIds.png"),
    "cityscapes-trainids": ("_leftImg8bit", "_gtFine_labelTrainIds.png"),
}


def find_label(labels: Path, rel: str, label_map: str | None = None) -> Path:
    """The label file of the image ``rel`` (relative to its folder) under ``labels``.

    The same relative name, or it as PNG; or the dataset's own name for it (``LABEL_NAMES``).
    """
    same = labels / rel
    candidates = [same, same.with_suffix(".png")]
    if label_map in LABEL_NAMES:
        image_end, label_end = LABEL_NAMES[label_map]
        if same.stem.endswith(image_end):
            candidates.append(same.with_name(same.stem[: -len(image_end)] + label_end))
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        names = ", ".join(c.relative_to(labels).as_posix() for c in dict.fromkeys(candidates))
        raise ImageError("label_not_found", f"no label for {rel} under {labels}: looked for {names}")
    return found


def list_images(folder: Path | str) -> list[Path]:
    """Image files under ``folder`` (recursively), sorted by relative path for deterministic ids."""
    root = Path(folder)
    return sorted(
        (p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: p.relative_to(root).as_posix(),
    )


#: zlib level of the mask PNGs (1: fastest; the decoded mask is the same at every level).
MASK_PNG_LEVEL = 1


def mask_png(mask: NDArray[np.bool_]) -> bytes:
    """(H, W) bool -> 8-bit PNG bytes, 255 = road, 0 = not road.

    zlib level 1: a two-valued mask compresses well at any level, and level 1 encodes about twice as fast
    as the default 6 (one /segment encodes up to three masks).
    """
    buf = io.BytesIO()
    pixels = np.ascontiguousarray(mask, dtype=bool).view(np.uint8) * np.uint8(255)
    Image.fromarray(pixels).save(buf, format="PNG", optimize=False, compress_level=MASK_PNG_LEVEL)
    return buf.getvalue()


def weight_png(weight: NDArray[np.floating]) -> bytes:
    """(H, W) weights in [0, 1] -> 8-bit grey PNG bytes, 255 = weight 1 (the prior alone)."""
    buf = io.BytesIO()
    pixels = np.rint(np.clip(np.asarray(weight, dtype=np.float32), 0.0, 1.0) * 255).astype(np.uint8)
    Image.fromarray(pixels).save(buf, format="PNG", optimize=False, compress_level=MASK_PNG_LEVEL)
    return buf.getvalue()


def overlay(
    image: NDArray[np.uint8], mask: NDArray[np.bool_], colour: tuple[int, int, int] = ROAD_COLOUR
) -> NDArray[np.uint8]:
    """The image with the road mask blended in ``colour`` (for people to look at)."""
    out = image.astype(np.float32)
    c = np.asarray(colour, dtype=np.float32)
    out[mask] = (1 - OVERLAY_ALPHA) * out[mask] + OVERLAY_ALPHA * c
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def encode_png(image: NDArray[np.uint8]) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def encode_jpeg(image: NDArray[np.uint8], quality: int = 85) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()

"""The segmenter interface: any network that maps an RGB image to per-pixel class logits.

Images are ``(H, W, 3) uint8`` RGB arrays throughout. Logits come back at the image's own size as
``(C, H, W) float32``: the input is resized to the network's input size (or padded to its stride) and
the logits are resized (or cropped) back, as logits.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn
from torch.nn import functional as F

from app.errors import UserError

Image = NDArray[np.uint8]


class ModelError(UserError, RuntimeError):
    """A model could not be built, loaded or run; the message says what to change."""

    code = "model_error"


@dataclass(frozen=True)
class Preprocessing:
    """How an image becomes the network's input tensor.

    ``x' = ((x * input_scale) - mean) / std * output_scale`` per channel, in ``channel_order``.
    ESPNet standardises 0-255 values and then divides by 255 (input_scale 1, output_scale 1/255);
    ESPNetv2 divides by 255 first and uses ImageNet statistics (input_scale 1/255, output_scale 1).

    Attributes:
        resize_to: (H, W) the network runs at, whatever the image's aspect (a fixed-size network).
        short_side: run at the image's own aspect with its shorter side scaled to this many pixels, each
            side rounded to the nearest multiple of ``stride`` (so the aspect is kept to within half a
            stride per side, and a frame of any resolution is seen at the scale the network works at).
        With neither, the network runs at the image's own size padded to ``stride``.
    """

    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    channel_order: Literal["RGB", "BGR"] = "RGB"
    input_scale: float = 1.0 / 255.0
    output_scale: float = 1.0
    stride: int = 32
    resize_to: tuple[int, int] | None = None
    short_side: int | None = None

    def __post_init__(self) -> None:
        if self.channel_order not in ("RGB", "BGR"):
            raise ModelError(f"channel_order must be 'RGB' or 'BGR', got {self.channel_order!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or any(s <= 0 for s in self.std):
            raise ModelError(f"mean and std need 3 values each, std > 0; got {self.mean}, {self.std}")
        if self.stride < 1:
            raise ModelError(f"stride must be >= 1, got {self.stride}")
        if self.resize_to is not None and (
            len(self.resize_to) != 2 or any(v < 1 or v % self.stride for v in self.resize_to)
        ):
            raise ModelError(f"resize_to must be (H, W), multiples of the stride {self.stride}; got {self.resize_to}")
        if self.short_side is not None and (self.resize_to is not None or self.short_side < self.stride):
            raise ModelError(
                f"short_side needs no resize_to and at least the stride {self.stride}; got {self.short_side}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def resizes(self) -> bool:
        """Whether the input is resampled (and the logits resampled back), not padded and cropped."""
        return self.resize_to is not None or self.short_side is not None

    def input_size(self, h: int, w: int) -> tuple[int, int]:
        """(H', W') the network runs at for an (h, w) image."""
        if self.resize_to is not None:
            return self.resize_to
        s = self.stride
        if self.short_side is not None:
            scale = self.short_side / min(h, w)
            return (max(s, round(h * scale / s) * s), max(s, round(w * scale / s) * s))
        return (-(-h // s) * s, -(-w // s) * s)

    def with_short_side(self, short_side: int | None) -> Preprocessing:
        """The same preprocessing at another working scale (None: unchanged); refused for a fixed size."""
        if short_side is None or short_side == self.short_side:
            return self
        if self.resize_to is not None:
            raise ModelError(f"this network runs at a fixed {self.resize_to}; it takes no short side")
        return replace(self, short_side=int(short_side))

    def to_tensor(self, images: Sequence[Image]) -> Tensor:
        """(N, H, W, 3) uint8 RGB of one size -> (N, 3, H', W') float32 network input."""
        arr = np.stack(images)
        x = torch.from_numpy(arr).permute(0, 3, 1, 2).float()
        if self.channel_order == "BGR":
            x = x.flip(1)
        mean = torch.tensor(self.mean).view(1, 3, 1, 1)
        std = torch.tensor(self.std).view(1, 3, 1, 1)
        x = (x * self.input_scale - mean) / std * self.output_scale
        h, w = arr.shape[1:3]
        th, tw = self.input_size(h, w)
        if self.resizes and (th, tw) != (h, w):
            x = F.interpolate(x, size=(th, tw), mode="bilinear", align_corners=False)
        elif (th, tw) != (h, w):
            x = F.pad(x, (0, tw - w, 0, th - h))  # zero = the mean colour after standardising
        return x.contiguous()

    def restore(self, logits: Tensor, h: int, w: int) -> Tensor:
        """Undo ``to_tensor``'s geometry on (N, C, H', W') logits -> (N, C, h, w)."""
        if self.resizes:
            if logits.shape[2:] != (h, w):
                logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
            return logits
        return logits[:, :, :h, :w]


@dataclass
class SegmenterOutput:
    """One batch through a segmenter.

    Attributes:
        logits: (N, C, H, W) float32 at the images' own size.
        features: (N, F, h, w) encoder features, when the network exposes them.
    """

    logits: NDArray[np.float32]
    features: Tensor | None = None


def check_image(image: Image) -> Image:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ModelError(f"images must be (H, W, 3) uint8 RGB arrays, got shape {arr.shape} dtype {arr.dtype}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ModelError(f"image is empty: {arr.shape}")
    return arr


@dataclass
class Segmenter:
    """A segmentation network behind one small interface.

    Attributes:
        name: registry name (or the file it came from).
        class_names: one per output channel.
        road_class: index of the road class.
        void_class: index of the class that means background/void, or None.
        preprocessing: how images are turned into input tensors.
        weights_sha256: hash of the weight file, for manifests and /version.
        forward_fn: (N, 3, H', W') -> (logits (N, C, H', W'), features or None).
        label_maps: optional maps from these classes to a dataset's label ids (e.g. "camvid").
        feature_info: what ``features`` are (for descriptors and manifests).
        runtime: what runs ``forward_fn`` (``eager``, ``onnx``, or ``file`` for a user's network).
        prepare_fn: readies the runtime for one network input shape before it is needed (None: nothing to do).
    """

    name: str
    class_names: tuple[str, ...]
    road_class: int
    void_class: int | None
    preprocessing: Preprocessing
    weights_sha256: str | None
    forward_fn: Callable[[Tensor], tuple[Tensor, Tensor | None]]
    label_maps: dict[str, tuple[int, ...]] = field(default_factory=dict)
    feature_info: str | None = None
    runtime: str = "eager"
    prepare_fn: Callable[[tuple[int, int]], bool] | None = None

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def label_map(self, name: str | None = None) -> tuple[str | None, tuple[int, ...]]:
        """(name, each class's label value) of the label encoding ``name``.

        None: the network's first map (camvid for a built-in network), or, for a network without maps, its
        own class ids (name None). A label value no class maps to is one the dataset leaves unscored.
        """
        if name is None:
            return next(iter(self.label_maps.items()), (None, tuple(range(self.num_classes))))
        if name not in self.label_maps:
            raise ModelError(f"{self.name} has no label map {name!r}; it has: {', '.join(self.label_maps) or 'none'}")
        return name, self.label_maps[name]

    def run(self, images: Sequence[Image]) -> SegmenterOutput:
        """Run a batch of same-size images; logits at their size, plus encoder features if any."""
        logits, features = self.run_on_device(images)
        return SegmenterOutput(np.ascontiguousarray(logits.cpu().numpy(), dtype=np.float32), features)

    @torch.inference_mode()
    def run_on_device(self, images: Sequence[Image]) -> tuple[Tensor, Tensor | None]:
        """As ``run``, with the (N, C, H, W) float32 logits left on the network's device (features on the CPU).

        The size is restored there too: on a GPU the resize back to the image is cheap, and the logits
        (13 MB at 480x360) need never be copied where only their labels and a few pixels are read.
        """
        if not images:
            raise ModelError("run() needs at least one image")
        imgs = [check_image(im) for im in images]
        h, w = imgs[0].shape[:2]
        if any(im.shape[:2] != (h, w) for im in imgs):
            raise ModelError("a batch must hold images of one size; use logits_batch() for mixed sizes")
        x = self.preprocessing.to_tensor(imgs)
        logits, features = self.forward_fn(x)
        if logits.ndim != 4 or logits.shape[1] != self.num_classes:
            raise ModelError(
                f"{self.name} returned logits of shape {tuple(logits.shape)}; expected (N, {self.num_classes}, H, W)"
            )
        out = self.preprocessing.restore(logits.float(), h, w)
        return out, (None if features is None else features.cpu())

    def logits(self, image: Image) -> NDArray[np.float32]:
        """(H, W, 3) uint8 -> (C, H, W) float32."""
        return self.run([image]).logits[0]

    def logits_batch(self, images: Sequence[Image]) -> list[NDArray[np.float32]]:
        """Any number of images of any sizes -> one (C, H, W) array each (same-size ones batched)."""
        out: list[NDArray[np.float32] | None] = [None] * len(images)
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, im in enumerate(images):
            by_size.setdefault((int(np.shape(im)[0]), int(np.shape(im)[1])), []).append(i)
        for idx in by_size.values():
            res = self.run([images[i] for i in idx]).logits
            for j, i in enumerate(idx):
                out[i] = res[j]
        return [o for o in out if o is not None]

    def prepare(self, h: int, w: int) -> bool:
        """Ready the runtime for images of ``h`` x ``w`` (an export, say) now rather than at the first one."""
        return self.prepare_fn(self.preprocessing.input_size(h, w)) if self.prepare_fn else True

    def runtime_info(self) -> str:
        """What runs the network, for /version and logs (not part of an index's identity)."""
        describe = getattr(self.forward_fn, "describe", None)
        return str(describe()) if callable(describe) else self.runtime

    def describe(self) -> dict[str, Any]:
        """What a manifest or /version says about this network."""
        return {
            "name": self.name,
            "classes": list(self.class_names),
            "road_class": self.road_class,
            "void_class": self.void_class,
            "weights_sha256": self.weights_sha256,
            "preprocessing": self.preprocessing.to_dict(),
            "features": self.feature_info,
        }


def module_forward(module: nn.Module) -> Callable[[Tensor], tuple[Tensor, Tensor | None]]:
    """Wrap a module: use its ``forward_with_features`` when it has one, else ``forward``."""
    module.eval()
    fwf = getattr(module, "forward_with_features", None)
    if callable(fwf):
        return lambda x: fwf(x)

    def plain(x: Tensor) -> tuple[Tensor, Tensor | None]:
        out = module(x)
        if isinstance(out, tuple | list):  # (logits, features) from a scripted network
            return out[0], (out[1] if len(out) > 1 else None)
        return out, None

    return plain


# ----------------------------------------------------------------------------- bring your own network


def load_sidecar(model_path: Path) -> dict[str, Any]:
    """The JSON (or YAML) file beside a TorchScript/ONNX model that describes its classes and input."""
    for suffix in (".json", ".yaml", ".yml"):
        side = model_path.with_suffix(suffix)
        if side.is_file():
            break
    else:
        raise ModelError(
            f"{model_path} needs a sidecar {model_path.with_suffix('.json').name} describing it: "
            '{"class_names": [...], "road_class": 0, "mean": [...], "std": [...], "channel_order": "RGB", '
            '"input_scale": 0.00392, "stride": 32, "input_size": [352, 480] or null}'
        )
    text = side.read_text()
    try:
        if side.suffix == ".json":
            meta = json.loads(text)
        else:
            import yaml  # optional: only for YAML sidecars

            meta = yaml.safe_load(text)
    except Exception as e:
        raise ModelError(f"sidecar {side} is not valid {side.suffix[1:].upper()}: {e}") from e
    if not isinstance(meta, dict):
        raise ModelError(f"sidecar {side} must hold an object with the model's description")
    return meta


def sidecar_preprocessing(meta: dict[str, Any], where: str) -> tuple[tuple[str, ...], int, int | None, Preprocessing]:
    try:
        names = tuple(str(n) for n in meta["class_names"])
        road = int(meta["road_class"])
        void = None if meta.get("void_class") is None else int(meta["void_class"])
        size = meta.get("input_size")
        pre = Preprocessing(
            mean=tuple(float(v) for v in meta["mean"]),  # type: ignore[arg-type]
            std=tuple(float(v) for v in meta["std"]),  # type: ignore[arg-type]
            channel_order=meta.get("channel_order", "RGB"),
            input_scale=float(meta.get("input_scale", 1.0 / 255.0)),
            output_scale=float(meta.get("output_scale", 1.0)),
            stride=int(meta.get("stride", 32)),
            resize_to=None if size is None else (int(size[0]), int(size[1])),
            short_side=None if meta.get("short_side") is None else int(meta["short_side"]),
        )
    except ModelError as e:
        raise ModelError(f"sidecar {where}: {e}") from e
    except (KeyError, TypeError, ValueError) as e:
        raise ModelError(f"sidecar {where} is missing or has a bad field: {e}") from e
    if len(names) < 2 or not 0 <= road < len(names) or (void is not None and not 0 <= void < len(names)):
        raise ModelError(f"sidecar {where}: need >= 2 class_names and road/void indices inside them")
    return names, road, void, pre


def probe_classes(seg: Segmenter) -> Segmenter:
    """Run a tiny image to check that the network's output channels match its class list."""
    pre = seg.preprocessing
    h, w = pre.resize_to or (pre.stride * 2, pre.stride * 2)
    try:
        with torch.inference_mode():
            logits, _ = seg.forward_fn(pre.to_tensor([np.zeros((h, w, 3), np.uint8)]))
    except Exception as e:
        raise ModelError(f"{seg.name} failed on a {h}x{w} probe image: {e}") from e
    if logits.ndim != 4 or logits.shape[1] != seg.num_classes:
        raise ModelError(
            f"{seg.name}: its description lists {seg.num_classes} classes but the network outputs "
            f"shape {tuple(logits.shape)}; fix class_names in the sidecar"
        )
    return seg

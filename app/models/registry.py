"""Built-in segmentation networks by stable name, in the style of torchvision's weights registry.

Each entry carries where its weights were published (repository at a commit), their sha256, the
exact preprocessing, the classes and the accuracy measured on CamVid with that preprocessing.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from app.models import classes as cls
from app.models.espnet import ESPNet
from app.models.espnetv2 import SCALE_CHANNELS, ESPNetv2Seg
from app.models.runtime import EAGER, Execution, make_forward
from app.models.segmenter import (
    ModelError,
    Preprocessing,
    Segmenter,
    load_sidecar,
    module_forward,
    probe_classes,
)
from app.models.segmenter import sidecar_preprocessing as _sidecar
from app.models.weights import WeightsError, WeightsFile, resolve, sha256_of

_ESPNET_REPO = "https://github.com/sacmehta/ESPNet/raw/afe71c38edaee3514ca44e0adcafdf36109bf437"
_EDGENETS_REPO = "https://github.com/sacmehta/EdgeNets/raw/2b232d3f7fb60658755dad1ebca0ffc895cc795e"
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
#: The working scale of the built-in networks (``Preprocessing.short_side``): a frame of any size and aspect
#: is run with its shorter side at this many pixels. ESPNetv2's 352 gives CamVid's 480x360 frames the
#: 480x352 input its accuracy was measured at; ESPNet's 360 runs them at their own size, as it was trained.
ESPNETV2_SHORT_SIDE = 352
ESPNET_SHORT_SIDE = 360


@dataclass(frozen=True)
class ModelEntry:
    """One built-in network."""

    name: str
    build: Callable[[], nn.Module]
    weights: WeightsFile
    class_names: tuple[str, ...]
    road_class: int
    void_class: int | None
    preprocessing: Preprocessing
    label_maps: dict[str, tuple[int, ...]] = field(default_factory=dict)
    #: Measured on CamVid with this preprocessing (road IoU / mIoU in %), per query set.
    reference_accuracy: dict[str, float] = field(default_factory=dict)
    feature_info: str = ""
    notes: str = ""

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "classes": list(self.class_names),
            "road_class": self.class_names[self.road_class],
            "input_size": _input_size_text(self.preprocessing),
            "preprocessing": self.preprocessing.to_dict(),
            "weights": {
                "file": self.weights.filename,
                "url": self.weights.url,
                "sha256": self.weights.sha256,
            },
            "label_maps": list(self.label_maps),
            "reference_accuracy": self.reference_accuracy,
            "notes": self.notes,
        }


def _espnet_pre(mean: tuple[float, float, float], std: tuple[float, float, float]) -> Preprocessing:
    # BGR, ((x - mean) / std) / 255: what the authors' loader does (assets README)
    return Preprocessing(mean=mean, std=std, channel_order="BGR", input_scale=1.0, output_scale=1 / 255, stride=8,
                         short_side=ESPNET_SHORT_SIDE)  # fmt: skip


def _input_size_text(pre: Preprocessing) -> str | tuple[int, int]:
    if pre.resize_to is not None:
        return pre.resize_to
    if pre.short_side is not None:
        return f"shorter side {pre.short_side}, the image's aspect, sides rounded to x{pre.stride}"
    return f"image size padded to x{pre.stride}"


_V2_PRE = Preprocessing(mean=_IMAGENET_MEAN, std=_IMAGENET_STD, short_side=ESPNETV2_SHORT_SIDE)
_V2_SHA = {
    0.5: "9412a86a30f137540ef945d08da3cb7191448956c56c41a64210dab443a9f65f",
    2.0: "a72d59699801c7ce8e8b89a53af9097eaaa60dc12180ecde86fd700ba1222fe8",
}
_V2_ACC = {
    2.0: {"seq05vd_road_iou": 85.6, "seq05vd_miou": 51.7, "0001TP_dusk_road_iou": 67.4},
}
#: The label encodings every built-in network scores against, the first the default (``Segmenter.label_map``):
#: CamVid's ids (the assets'), Cityscapes' labelIds (gtFine ``*_labelIds.png``, KITTI's semantic labels) and
#: Cityscapes' trainIds (255 = ignore).
_CITY_MAP = {
    "camvid": cls.CITYSCAPES_TO_CAMVID,
    "cityscapes": cls.CITYSCAPES_TO_LABEL_IDS,
    "cityscapes-trainids": cls.CITYSCAPES_TO_TRAIN_IDS,
}
_CAMVID_MAP = {
    "camvid": tuple(range(12)),
    "cityscapes": cls.CAMVID_TO_LABEL_IDS,
    "cityscapes-trainids": cls.CAMVID_TO_TRAIN_IDS,
}


def _v2(scale: float) -> ModelEntry:
    local = f"espnetv2_s{scale}_cityscapes20_1024x512.pth"
    return ModelEntry(
        name=f"espnetv2-s{scale}-cityscapes",
        build=lambda: ESPNetv2Seg(scale, classes=20),
        weights=WeightsFile(
            filename=local,
            url=f"{_EDGENETS_REPO}/model/segmentation/model_zoo/espnetv2/espnetv2_s_{scale}_city_1024x512.pth",
            sha256=_V2_SHA.get(scale),
        ),
        class_names=cls.CITYSCAPES_CLASSES,
        road_class=cls.CITYSCAPES_ROAD,
        void_class=cls.CITYSCAPES_BACKGROUND,
        preprocessing=_V2_PRE,
        label_maps=_CITY_MAP,
        reference_accuracy=_V2_ACC.get(scale, {}),
        feature_info=f"base_net level4, {SCALE_CHANNELS[scale][3]} channels at 1/16",
        notes="Cityscapes-trained (never saw CamVid); run at 480x352 on CamVid's 480x360 frames."
        + ("" if scale in _V2_SHA else " Weight hash not pinned here: supply the file locally."),
    )


ENTRIES: dict[str, ModelEntry] = {
    "espnet-camvid": ModelEntry(
        name="espnet-camvid",
        build=lambda: ESPNet(classes=12, skip_from_b1=True),
        weights=WeightsFile(
            filename="espnet_p2q8_camvid12.pth",
            url=f"{_ESPNET_REPO}/pretrained/decoder/espnet_p_2_q_8_camvid.pth",
            sha256="7d354a257170322086dcd4c1e89a482454cf2c9d30b085e70883878dd59301af",
            size_bytes=1460677,
        ),
        class_names=cls.CAMVID_CLASSES,
        road_class=cls.CAMVID_ROAD,
        void_class=cls.CAMVID_VOID,
        preprocessing=_espnet_pre((110.331, 108.409, 105.033), (72.126, 72.691, 69.904)),
        label_maps=_CAMVID_MAP,
        reference_accuracy={"seq05vd_road_iou": 93.8, "seq05vd_miou": 54.3, "0001TP_dusk_road_iou": 90.2},
        feature_info="encoder b3, 256 channels at 1/8",
        notes="Trained on CamVid train (which includes 62 dusk 0001TP frames).",
    ),
    "espnet-cityscapes": ModelEntry(
        name="espnet-cityscapes",
        build=lambda: ESPNet(classes=20, skip_from_b1=False),
        weights=WeightsFile(
            filename="espnet_p2q8_cityscapes20.pth",
            url=f"{_ESPNET_REPO}/pretrained/decoder/espnet_p_2_q_8.pth",
            sha256="343b0e77e8545d36113c4f3efbf1ee349256f25c97c9f9d5ddefe45f2f49763e",
            size_bytes=1501621,
        ),
        class_names=cls.CITYSCAPES_CLASSES,
        road_class=cls.CITYSCAPES_ROAD,
        void_class=cls.CITYSCAPES_BACKGROUND,
        preprocessing=_espnet_pre((72.3923111, 82.90893555, 73.15840149), (45.3192215, 46.15289307, 44.91483307)),
        label_maps=_CITY_MAP,
        reference_accuracy={"seq05vd_road_iou": 74.2, "seq05vd_miou": 35.8, "0001TP_dusk_road_iou": 40.9},
        feature_info="encoder b3, 256 channels at 1/8",
        notes="Cityscapes-trained, fed CamVid frames at 480x360: weak even in daytime.",
    ),
    **{f"espnetv2-s{s}-cityscapes": _v2(s) for s in (0.5, 1.0, 1.5, 2.0)},
}


def names() -> list[str]:
    return list(ENTRIES)


def get_entry(name: str) -> ModelEntry:
    try:
        return ENTRIES[name]
    except KeyError:
        raise ModelError(
            f"unknown segmenter {name!r}; valid names: {', '.join(ENTRIES)} "
            "(or a path to a TorchScript .pt/.ts or .onnx file with a JSON sidecar)"
        ) from None


def _load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(f"{path} could not be read as a PyTorch state_dict: {e}") from e
    if not isinstance(sd, dict):
        raise WeightsError(f"{path} holds a {type(sd).__name__}, expected a state_dict")
    return sd


def build_builtin(
    name: str,
    weights_dir: Path | str | None = None,
    threads: int | None = None,
    short_side: int | None = None,
    execution: Execution = EAGER,
) -> Segmenter:
    """A built-in network; ``short_side`` sets its working scale (None: the entry's), ``execution`` where and
    how it runs (eager PyTorch on the CPU unless told otherwise)."""
    entry = get_entry(name)
    if threads:
        torch.set_num_threads(threads)
    path = resolve(entry.weights, weights_dir)
    module = entry.build()
    try:
        module.load_state_dict(_load_state_dict(path), strict=True)
    except RuntimeError as e:
        raise WeightsError(f"{path} does not fit {name}: {str(e).splitlines()[0]}") from e
    sha = entry.weights.sha256 or sha256_of(path)
    forward, runtime, prepare = make_forward(module, name, sha, threads, execution)
    return Segmenter(
        name=name,
        class_names=entry.class_names,
        road_class=entry.road_class,
        void_class=entry.void_class,
        preprocessing=entry.preprocessing.with_short_side(short_side),
        weights_sha256=sha,
        forward_fn=forward,
        label_maps=dict(entry.label_maps),
        feature_info=entry.feature_info,
        runtime=runtime,
        prepare_fn=prepare,
    )


def load_torchscript(path: Path | str, threads: int | None = None) -> Segmenter:
    """A user's TorchScript network with its sidecar; output (N, C, H, W) logits (or (logits, features))."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"TorchScript file {p} does not exist")
    if threads:
        torch.set_num_threads(threads)
    meta = load_sidecar(p)
    names_, road, void, pre = _sidecar(meta, str(p))
    try:
        module = torch.jit.load(str(p), map_location="cpu")
    except Exception as e:
        raise ModelError(f"{p} is not a loadable TorchScript file: {e}") from e
    seg = Segmenter(
        name=str(meta.get("name", p.stem)),
        class_names=names_,
        road_class=road,
        void_class=void,
        preprocessing=pre,
        weights_sha256=sha256_of(p),
        forward_fn=module_forward(module),
        label_maps={k: tuple(v) for k, v in meta.get("label_maps", {}).items()},
        feature_info=meta.get("features"),
        runtime="torchscript",
    )
    return probe_classes(seg)


def load_onnx(path: Path | str, threads: int | None = None) -> Segmenter:
    """A user's ONNX network, run by ONNX Runtime on the CPU, with its sidecar."""
    p = Path(path)
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ModelError("ONNX models need onnxruntime (a dependency of simplace): pip install onnxruntime") from e
    meta = load_sidecar(p)
    names_, road, void, pre = _sidecar(meta, str(p))
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        sess = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise ModelError(f"{p} is not a loadable ONNX model: {e}") from e
    input_name = sess.get_inputs()[0].name

    def fwd(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        outs = sess.run(None, {input_name: x.numpy()})
        return torch.from_numpy(outs[0]), (torch.from_numpy(outs[1]) if len(outs) > 1 else None)

    seg = Segmenter(
        name=str(meta.get("name", p.stem)),
        class_names=names_,
        road_class=road,
        void_class=void,
        preprocessing=pre,
        weights_sha256=sha256_of(p),
        forward_fn=fwd,
        label_maps={k: tuple(v) for k, v in meta.get("label_maps", {}).items()},
        feature_info=meta.get("features"),
        runtime="onnx",
    )
    return probe_classes(seg)


def get_segmenter(
    name_or_path: str,
    weights_dir: Path | str | None = None,
    threads: int | None = None,
    short_side: int | None = None,
    execution: Execution = EAGER,
) -> Segmenter:
    """A segmenter by registry name, or from a TorchScript (.pt, .ts) / ONNX (.onnx) file with a sidecar.

    ``short_side``: the built-in networks' working scale (None: the registry's); a file's sidecar sets its own.
    ``execution``: the built-in networks' device, precision and runtime; a file runs as it is, on the CPU.
    """
    if name_or_path in ENTRIES:
        return build_builtin(name_or_path, weights_dir, threads, short_side, execution)
    if short_side is not None:
        raise ModelError(f"--input-short-side is for the built-in networks; set short_side in {name_or_path}'s sidecar")
    if execution.device.strip().lower() not in ("auto", "cpu") or execution.precision != "fp32":
        raise ModelError(f"a network from a file ({name_or_path}) runs on the CPU in fp32; use device auto or cpu")
    p = Path(name_or_path)
    if p.suffix in (".pt", ".ts", ".torchscript"):
        return load_torchscript(p, threads)
    if p.suffix == ".onnx":
        return load_onnx(p, threads)
    return build_builtin(name_or_path)  # raises the "unknown name" error listing valid names


def config_hash(seg: Segmenter) -> str:
    """Short identity of a segmenter: weights plus preprocessing (changes when either does)."""
    h = hashlib.sha256(f"{seg.name}|{seg.weights_sha256}|{seg.preprocessing.to_dict()}".encode())
    return h.hexdigest()[:16]

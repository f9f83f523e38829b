"""Segmenters and descriptors on the real weights and frames (skipped where the assets are absent)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from app.core.metrics import IoUAccumulator
from app.execution import RuntimeName
from app.imaging import decode
from app.models import registry
from app.models.descriptors import ThumbnailDescriptor, get_descriptor
from app.models.espnetv2 import SCALE_CHANNELS, ESPNetv2Seg
from app.models.runtime import Execution
from app.models.segmenter import ModelError
from app.models.weights import WeightsError


def _seq05(camvid: Path) -> list[Path]:
    return sorted((camvid / "test").glob("Seq05VD_*.png"))


def _score(seg: registry.Segmenter, camvid: Path) -> tuple[float, float]:
    """Road IoU and mIoU (%) on the 171 Seq05VD test frames, the assets README's protocol."""
    acc = IoUAccumulator(n_classes=11, void=11)
    to_camvid = np.asarray(seg.label_maps["camvid"])
    for f in _seq05(camvid):
        pred = to_camvid[seg.logits(decode(f)).argmax(0)]
        pred[pred == 11] = -1  # a void/background prediction counts as wrong
        acc.add(pred, np.asarray(Image.open(camvid / "testannot" / f.name)))
    return 100 * float(acc.iou()[3]), 100 * acc.miou()


def test_the_cityscapes_label_maps_agree_with_the_camvid_mapping_and_each_other() -> None:
    from app.models import classes as cls

    # trainId 255 is the background class (19) of the Cityscapes networks
    train = [19 if t == 255 else t for t in cls.CAMVID_TO_TRAIN_IDS]
    # each CamVid class goes to a Cityscapes class the assets' Cityscapes -> CamVid mapping sends back to it
    assert [cls.CITYSCAPES_TO_CAMVID[t] for t in train] == list(range(12))
    assert list(cls.CAMVID_TO_LABEL_IDS) == [cls.CITYSCAPES_TO_LABEL_IDS[t] for t in train]
    assert cls.CITYSCAPES_TO_LABEL_IDS[cls.CITYSCAPES_ROAD] == 7 and cls.CITYSCAPES_TO_LABEL_IDS[-1] == 0
    for name in registry.names():  # every built-in network scores against the three, camvid the default
        e = registry.get_entry(name)
        assert list(e.label_maps) == ["camvid", "cityscapes", "cityscapes-trainids"], name
        assert e.label_maps["cityscapes"][e.road_class] == 7 and e.label_maps["cityscapes-trainids"][e.road_class] == 0
        assert e.void_class is not None and e.label_maps["cityscapes-trainids"][e.void_class] == 255
        for m in ("cityscapes", "cityscapes-trainids"):  # no two classes share a value: each is scored apart
            assert len(set(e.label_maps[m])) == len(e.class_names), (name, m)


@pytest.mark.parametrize(
    ("name", "road", "miou"),
    [("espnet-camvid", 93.8, 54.3), ("espnet-cityscapes", 74.2, None), ("espnetv2-s2.0-cityscapes", 85.6, None)],
)
def test_golden_accuracy_on_seq05vd(
    name: str, road: float, miou: float | None, weights_dir: Path, camvid: Path
) -> None:
    seg = registry.get_segmenter(name, weights_dir)
    got_road, got_miou = _score(seg, camvid)
    assert got_road == pytest.approx(road, abs=0.5)
    if miou is not None:
        assert got_miou == pytest.approx(miou, abs=0.5)


def test_small_espnetv2_runs_at_image_size(weights_dir: Path, camvid: Path) -> None:
    seg = registry.get_segmenter("espnetv2-s0.5-cityscapes", weights_dir)
    img = decode(_seq05(camvid)[0])
    out = seg.run([img, img])
    assert out.logits.shape == (2, 20, 360, 480) and out.logits.dtype == np.float32
    assert out.features is not None and out.features.shape[1] == SCALE_CHANNELS[0.5][3]
    np.testing.assert_allclose(out.logits[0], seg.logits(img), atol=1e-4)  # batch equals single
    road = (out.logits[0].argmax(0) == seg.road_class).mean()
    assert 0.2 < road < 0.6  # a street scene: a good share of road
    odd = seg.logits(np.ascontiguousarray(img[:301, :417]))  # any size: resized to 480x352 and back
    assert odd.shape == (20, 301, 417)


def test_espnet_pads_to_its_stride(weights_dir: Path, camvid: Path) -> None:
    seg = registry.get_segmenter("espnet-camvid", weights_dir)
    img = np.ascontiguousarray(decode(_seq05(camvid)[0])[:300, :450])  # not multiples of 8
    logits = seg.logits(img)
    assert logits.shape == (12, 300, 450)


@pytest.mark.parametrize("scale", [0.5, 1.0, 1.5, 2.0])
def test_espnetv2_builds_at_every_published_scale(scale: float) -> None:
    net = ESPNetv2Seg(scale, classes=20).eval()
    with torch.inference_mode():
        logits, feats = net.forward_with_features(torch.zeros(1, 3, 64, 96))
    assert logits.shape == (1, 20, 64, 96)
    assert feats.shape == (1, SCALE_CHANNELS[scale][3], 4, 6)


def test_torchscript_export_gives_the_same_logits(weights_dir: Path, camvid: Path, tmp_path: Path) -> None:
    seg = registry.get_segmenter("espnetv2-s0.5-cityscapes", weights_dir)
    net = registry.ENTRIES["espnetv2-s0.5-cityscapes"].build()
    sd = torch.load(weights_dir / "espnetv2_s0.5_cityscapes20_1024x512.pth", map_location="cpu", weights_only=True)
    net.load_state_dict(sd)
    net.eval()
    traced = torch.jit.trace(net, torch.zeros(1, 3, 352, 480))
    path = tmp_path / "mynet.pt"
    traced.save(str(path))
    pre = seg.preprocessing
    sidecar = {
        "name": "mynet",
        "class_names": list(seg.class_names),
        "road_class": 0,
        "void_class": 19,
        "mean": list(pre.mean),
        "std": list(pre.std),
        "channel_order": "RGB",
        "input_scale": pre.input_scale,
        "stride": 32,
        "input_size": [352, 480],
    }
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    mine = registry.get_segmenter(str(path))
    img = decode(_seq05(camvid)[3])
    np.testing.assert_allclose(mine.logits(img), seg.logits(img), atol=1e-4)
    assert mine.weights_sha256 and len(mine.weights_sha256) == 64
    # a sidecar with the wrong class count is refused with a message, not a traceback from torch
    sidecar["class_names"] = sidecar["class_names"][:12]
    sidecar["void_class"] = None
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    with pytest.raises(ModelError, match="lists 12 classes but the network outputs"):
        registry.get_segmenter(str(path))
    path.with_suffix(".json").unlink()
    with pytest.raises(ModelError, match="needs a sidecar"):
        registry.get_segmenter(str(path))


def test_unknown_name_lists_valid_ones() -> None:
    with pytest.raises(ModelError, match="espnet-camvid, espnet-cityscapes"):
        registry.get_segmenter("deeplab")


def test_wrong_hash_and_corrupt_files_are_clear_errors(
    weights_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SIMPLACE_CACHE_DIR", str(tmp_path / "cache"))
    bad = tmp_path / "w"
    bad.mkdir()
    data = bytearray((weights_dir / "espnetv2_s0.5_cityscapes20_1024x512.pth").read_bytes())
    data[1000] ^= 0xFF
    (bad / "espnetv2_s0.5_cityscapes20_1024x512.pth").write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="expected 9412a86a"):
        registry.get_segmenter("espnetv2-s0.5-cityscapes", bad)
    # an entry without a pinned hash: a garbage file is reported as unreadable, never loaded blindly
    (bad / "espnetv2_s1.0_cityscapes20_1024x512.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="could not be read as a PyTorch state_dict"):
        registry.get_segmenter("espnetv2-s1.0-cityscapes", bad)
    # a valid checkpoint of another network does not fit
    shutil.copy(
        weights_dir / "espnetv2_s0.5_cityscapes20_1024x512.pth", bad / "espnetv2_s1.5_cityscapes20_1024x512.pth"
    )
    with pytest.raises(WeightsError, match=r"does not fit espnetv2-s1\.5-cityscapes"):
        registry.get_segmenter("espnetv2-s1.5-cityscapes", bad)
    # missing everywhere, and unpinned: no download is attempted
    with pytest.raises(WeightsError, match="no pinned sha256"):
        registry.get_segmenter("espnetv2-s1.0-cityscapes", tmp_path / "empty")


def test_download_is_hash_checked_and_cached(
    tmp_path: Path, weights_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.models import weights as wmod

    src = weights_dir / "espnet_p2q8_camvid12.pth"
    wf = wmod.WeightsFile(src.name, src.resolve().as_uri(), registry.ENTRIES["espnet-camvid"].weights.sha256)
    monkeypatch.setenv("SIMPLACE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SIMPLACE_WEIGHTS_DIR", raising=False)
    got = wmod.resolve(wf)  # "downloads" from a file:// URL into the cache
    assert got == tmp_path / "cache" / src.name and wmod.sha256_of(got) == wf.sha256
    bad = wmod.WeightsFile("x.pth", src.resolve().as_uri(), "0" * 64)
    with pytest.raises(WeightsError, match="expected 0000"):
        wmod.resolve(bad)
    assert not (tmp_path / "cache" / "x.pth").exists()  # a failed download leaves nothing behind


# ----------------------------------------------------------------------------- descriptors


def _frames(camvid: Path) -> tuple[np.ndarray, np.ndarray]:
    a = decode(camvid / "test" / "Seq05VD_f00000.png")
    other = decode(sorted((camvid / "train").glob("0006R0_*.png"))[10])
    return a, other


@pytest.mark.parametrize("name", ["thumbnail", "encoder-grid"])
def test_descriptors_unit_norm_deterministic_batched(name: str, weights_dir: Path, camvid: Path) -> None:
    seg = registry.get_segmenter("espnetv2-s0.5-cityscapes", weights_dir)
    d = get_descriptor(name, seg)
    a, other = _frames(camvid)
    batch = d.describe_batch([a, other])
    assert batch.shape == (2, d.dim) and batch.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(batch, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(d.describe(a), batch[0], atol=1e-5)
    np.testing.assert_array_equal(d.describe(a), d.describe(a))
    # a slightly shifted, darker copy is closer to the frame than a frame of another drive is
    shifted = np.ascontiguousarray(np.roll(a, 6, axis=1) * 0.7).astype(np.uint8)
    s = d.describe(shifted)
    assert float(s @ batch[0]) > float(batch[1] @ batch[0]) + 0.05


def test_encoder_grid_reuses_the_forward_features(weights_dir: Path, camvid: Path) -> None:
    seg = registry.get_segmenter("espnetv2-s0.5-cityscapes", weights_dir)
    d = get_descriptor("encoder-grid", seg)
    a, _ = _frames(camvid)
    out = seg.run([a])
    np.testing.assert_allclose(d.describe_batch([a], out.features)[0], d.describe(a), atol=1e-6)


def test_thumbnail_ignores_global_brightness() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 200, size=(96, 128, 3), dtype=np.uint8)
    d = ThumbnailDescriptor()
    darker = (img * 0.5).astype(np.uint8)
    assert float(d.describe(img) @ d.describe(darker)) > 0.95


def test_onnx_export_gives_the_same_logits(weights_dir: Path, camvid: Path, tmp_path: Path) -> None:
    seg = registry.get_segmenter("espnet-camvid", weights_dir)
    net = registry.ENTRIES["espnet-camvid"].build()
    sd = torch.load(weights_dir / "espnet_p2q8_camvid12.pth", map_location="cpu", weights_only=True)
    net.load_state_dict(sd)
    net.eval()

    class LogitsOnly(torch.nn.Module):
        def __init__(self, m: torch.nn.Module) -> None:
            super().__init__()
            self.m = m

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.m(x)  # type: ignore[no-any-return]

    path = tmp_path / "espnet.onnx"
    torch.onnx.export(LogitsOnly(net), torch.zeros(1, 3, 360, 480), str(path), dynamo=False, opset_version=17,
                      input_names=["x"], output_names=["logits"])  # fmt: skip
    pre = seg.preprocessing
    path.with_suffix(".json").write_text(json.dumps({
        "name": "espnet-onnx", "class_names": list(seg.class_names), "road_class": 3, "void_class": 11,
        "mean": list(pre.mean), "std": list(pre.std), "channel_order": "BGR", "input_scale": 1.0,
        "output_scale": 1 / 255, "stride": 8, "input_size": [360, 480]}))  # fmt: skip
    mine = registry.get_segmenter(str(path))
    img = decode(_seq05(camvid)[5])
    np.testing.assert_allclose(mine.logits(img), seg.logits(img), atol=1e-3)


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One export cache for the runtimes that run the export: each network is exported once."""
    return tmp_path_factory.mktemp("exports")


@pytest.mark.parametrize("runtime,called", [("openvino", "OpenVINO"), ("onnx", "ONNX Runtime")])
@pytest.mark.parametrize("name", ["espnetv2-s2.0-cityscapes", "espnet-camvid"])
def test_the_exported_runtimes_give_eager_pytorchs_labels_and_descriptors_on_camvid(
    name: str, runtime: RuntimeName, called: str, weights_dir: Path, camvid: Path, export_dir: Path
) -> None:
    """The CPU runtimes (OpenVINO the default) run the built-in network's own export: same labels, same descriptor."""
    eager = registry.get_segmenter(name, weights_dir, threads=1)
    onnx_ex = Execution(runtime=runtime, export_dir=export_dir)
    onnx = registry.get_segmenter(name, weights_dir, threads=1, execution=onnx_ex)
    assert onnx.runtime == runtime and eager.runtime == "eager"
    assert onnx.prepare(360, 480) and onnx.runtime_info().startswith(called)
    desc_e, desc_o = get_descriptor("encoder-grid", eager), get_descriptor("encoder-grid", onnx)
    for f in _seq05(camvid)[:3]:
        img = decode(f)
        a, b = eager.run([img]), onnx.run([img])
        # measured (runtimes.json): 3.0e-4 (ESPNetv2) and 6.2e-5 (ESPNet) at most on logits spanning tens
        np.testing.assert_allclose(b.logits, a.logits, atol=2e-3)
        assert (b.logits.argmax(0) != a.logits.argmax(0)).mean() <= 1e-4
        np.testing.assert_allclose(desc_o.describe_batch([img], b.features)[0],
                                   desc_e.describe_batch([img], a.features)[0], atol=1e-5)  # fmt: skip


def test_a_local_weight_file_is_found_again_without_its_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.models import weights as wmod

    folder = tmp_path / "local"
    folder.mkdir()
    (folder / "net.pth").write_bytes(b"weights")
    pinned = wmod.WeightsFile("net.pth", "https://example.invalid/net.pth", hashlib.sha256(b"weights").hexdigest())
    monkeypatch.setenv("SIMPLACE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SIMPLACE_WEIGHTS_DIR", raising=False)
    assert wmod.resolve(pinned, folder) == folder / "net.pth"
    # the CLI after the server's set-up: no folder given, no network, and the same file is found
    again = wmod.resolve(pinned, download=False)
    assert again == tmp_path / "cache" / "net.pth" and again.read_bytes() == b"weights"
    # an unpinned file is never remembered: only a local folder may vouch for it
    (folder / "free.pth").write_bytes(b"x")
    free = wmod.WeightsFile("free.pth", "https://example.invalid/free.pth", None)
    assert wmod.resolve(free, folder) == folder / "free.pth"
    with pytest.raises(WeightsError, match="no pinned sha256"):
        wmod.resolve(free)

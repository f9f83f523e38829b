"""`simplace index calibrate`: the default's null statistics from a deployment camera's own frames."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app import imaging
from app.engine import Engine
from app.store.format import (
    CAMERA_FILES,
    CAMERA_FRAME_FILES,
    StoreError,
    calibration_window,
    read_manifest,
    resolve_index,
    verify_files,
)
from app.store.reader import ReferenceIndex
from app.store.writer import write_camera_calibration
from index_builder.build import build_index
from index_builder.calibrate import CalibrationError, calibrate, calibrate_geometry
from index_builder.grow import add_references, remove_references
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes


@pytest.fixture()
def refs(tmp_path: Path) -> Path:
    root = tmp_path / "refs"
    for i, place in enumerate(("placeA", "placeB", "placeC", "placeD")):
        write_scenes(root, 8, place, 100 * i)
    return root


@pytest.fixture()
def index(refs: Path, tmp_path: Path) -> Path:
    net = synthetic_torchscript(tmp_path / "net")
    return build_index(refs, tmp_path / "index", str(net), "thumbnail", batch_size=4, progress=False)


def _cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", "index", "calibrate", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)  # fmt: skip


def test_calibrating_on_the_references_reproduces_their_statistics_and_answers(index: Path, refs: Path) -> None:
    before = ReferenceIndex(index)
    queries = [synthetic_scene(900 + i) for i in range(4)]
    eng = Engine(before, Engine.from_index(index).segmenter, Engine.from_index(index).descriptor, alpha=0.1)
    answers = [eng.query(q, k=3, l=8) for q in queries]
    rc = _cli("--index", index, "--images", refs, "--name", "the references")
    assert rc.returncode == 0, rc.stderr
    assert "calibrated on 32 frames of 64x48" in rc.stdout
    after = ReferenceIndex(index)  # verified: the new files are listed and hashed in the manifest
    assert verify_files(index) == [] and set(CAMERA_FILES + CAMERA_FRAME_FILES) <= set(after.manifest["files"])
    cam = after.manifest["camera_calibration"]
    assert (cam["name"], cam["images"], cam["image_size"]) == ("the references", 32, [48, 64])
    np.testing.assert_array_equal(after.calibration, before.calibration)
    np.testing.assert_array_equal(after.corrections, before.corrections)
    np.testing.assert_array_equal(after.confidence, before.confidence)
    assert after.identity["calibration"]["name"] == "the references"
    assert after.identity["manifest_sha256"] != before.identity["manifest_sha256"]  # a reload sees the change
    eng2 = Engine(after, eng.segmenter, eng.descriptor, alpha=0.1)
    for q, (_, r) in zip(queries, answers, strict=True):
        a2, r2 = eng2.query(q, k=3, l=8)
        assert np.array_equal(r2.labels, r.labels) and r2.extra == r.extra
        assert eng2.reference_domain(a2).to_dict()["calibration"] == "the references"
    # --clear returns the index to the references' own statistics, and to a verified index
    rc = _cli("--index", index, "--clear")
    assert rc.returncode == 0, rc.stderr
    cleared = ReferenceIndex(index)
    assert cleared.camera_calibration is None and cleared.identity["calibration"] == "references"
    gone = CAMERA_FILES + CAMERA_FRAME_FILES
    assert not any((resolve_index(index) / f).exists() for f in gone) and verify_files(index) == []
    # each is a version of its own: calibrated (2), then cleared (3), the built one (1) left as it was
    assert (before.version, after.version, cleared.version) == (1, 2, 3)
    assert ReferenceIndex(resolve_index(index).parent / "2").manifest["version"]["operation"] == "calibrate"


def test_a_wide_cameras_calibration_makes_its_frames_the_home_geometry(index: Path, tmp_path: Path) -> None:
    fleet = tmp_path / "fleet"
    fleet.mkdir()
    for i in range(24):  # a wide camera's ordinary frames: 4:1 bands of daylight scenes
        Image.fromarray(np.ascontiguousarray(synthetic_scene(500 + i, 96, 128)[36:68])).save(fleet / f"f{i:03d}.png")
    info = calibrate(index, fleet, progress=False)
    assert info["image_size"] == [32, 128] and info["tested"] == 24
    idx = ReferenceIndex(index)
    assert idx.calibration.shape == (24,) and idx.confidence.shape == (24,)
    assert np.all(np.diff(idx.calibration) >= 0)
    eng = Engine.from_index(index)
    # the service readies the network for the references' frames and the camera's (height, width), in order
    assert eng.expected_sizes() == [(48, 64), (32, 128)]
    wide = np.ascontiguousarray(synthetic_scene(999, 96, 128)[36:68])
    a, _ = eng.query(wide, k=3, l=8)
    dom = eng.reference_domain(a).to_dict()
    assert dom["same"] is True and dom["calibration"] == "fleet" and dom["reference_aspect"] == 4.0
    # and now the references' own 4:3 frames are the other geometry
    a2, r2 = eng.query(synthetic_scene(999), k=3, l=8)
    assert eng.reference_domain(a2).same is False and "fleet: 4" in eng.reference_domain(a2).reasons[0]
    assert "correction_p_value" not in r2.extra
    # a file changed after calibrating is caught like any other of the index
    for name in ("camera_confidence.npy", "camera_frame_labels.npy"):  # in the version the calibration made
        f = resolve_index(index) / name
        kept = f.read_bytes()
        f.write_bytes(kept[:-1] + bytes([kept[-1] ^ 1]))
        with pytest.raises(StoreError, match=rf"{name.replace('.', '[.]')}: sha256 differs"):
            ReferenceIndex(index)
        f.write_bytes(kept)


def test_calibration_refuses_what_cannot_calibrate(index: Path, tmp_path: Path) -> None:
    few = write_scenes(tmp_path / "few", 5, "x", 700)
    with pytest.raises(CalibrationError, match="5 usable frames; a calibration needs at least 20"):
        calibrate(index, few, progress=False)
    mixed = write_scenes(tmp_path / "mixed", 12, "x", 700)
    write_scenes(mixed, 12, "y", 800, h=60, w=80)
    with pytest.raises(CalibrationError, match="2 sizes"):
        calibrate(index, mixed, progress=False)
    rc = _cli("--index", index)
    assert rc.returncode != 0 and "give --images" in rc.stderr
    assert read_manifest(index).get("camera_calibration") is None
    assert imaging.list_images(few)  # the frames are left as they were


def test_a_geometry_calibration_is_the_references_null_seen_through_that_geometrys_window(
    index: Path, tmp_path: Path
) -> None:
    before = ReferenceIndex(index)
    eng = Engine.from_index(index)
    queries = [synthetic_scene(900 + i) for i in range(3)]
    answers = [Engine(before, eng.segmenter, eng.descriptor, alpha=0.1).query(q, k=3, l=8)[1] for q in queries]
    # at the references' own geometry it is the build's null, value for value, and the answers do not move
    info = calibrate_geometry(index, (48, 64), progress=False)
    same = ReferenceIndex(index)
    assert (info["name"], info["images"], info["source"], info["window"]) == ("geometry-48x64", 32, "references", None)
    np.testing.assert_array_equal(same.calibration, before.calibration)
    np.testing.assert_array_equal(same.corrections, before.corrections)
    np.testing.assert_array_equal(same.confidence, before.confidence)
    eng_same = Engine(same, eng.segmenter, eng.descriptor, alpha=0.1)
    for q, r in zip(queries, answers, strict=True):
        r2 = eng_same.query(q, k=3, l=8)[1]
        assert np.array_equal(r2.labels, r.labels) and r2.extra == r.extra
    # a 4:1 camera: each reference measured through the centred band such a query sees, against the
    # neighbours the build found for it (an oracle from the stored arrays, NumPy's own argmax and bincount)
    rc = _cli("--index", index, "--geometry", "32x128")
    assert rc.returncode == 0, rc.stderr
    assert "calibrated for 128x32 frames from 32 references (geometry-32x128)" in rc.stdout
    wide = ReferenceIndex(index)
    rows = before.statistics_rows()
    assert rows is not None
    logits = np.asarray(before.logits, dtype=np.float32)
    assert before.manifest["store_resolution"] == [12, 16]
    band = slice(4, 8)  # of the 12 stored rows of 4:3 frames, a 4:1 query sees the middle 4
    assert wide.manifest["camera_calibration"]["window"] == [[band.start, band.stop], [0, 16]]
    lab = logits[:, :, band].argmax(1)
    n, c = len(before), logits.shape[1]
    cov = np.stack([np.bincount(x.ravel(), minlength=c) / x.size for x in lab])
    road = before.road_class
    dev, corr = [], []
    for i in range(n):
        keep = rows["calibration_neighbours"][i]
        keep = keep[keep >= 0]
        cl = cov[keep].mean(0)
        s = logits[np.sort(keep[:5])].mean(0)[:, band].argmax(0)
        union = (lab[i] == road) | (s == road)
        moved = np.where(union, s, lab[i])
        after = np.bincount(moved.ravel(), minlength=c) / moved.size
        dev.append(0.5 * np.abs(cov[i] - cl).sum())
        corr.append(0.5 * np.abs(cov[i] - cl).sum() - 0.5 * np.abs(after - cl).sum())
    np.testing.assert_allclose(wide.calibration, np.sort(dev), rtol=0, atol=1e-12)
    np.testing.assert_allclose(wide.corrections, np.sort(corr), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(wide.confidence, before.confidence)  # the references' own
    assert not np.array_equal(wide.calibration, before.calibration)
    # queries of that size are now of the calibrated geometry; the references' own 4:3 frames are not
    eng_wide = Engine.from_index(index)
    a, _ = eng_wide.query(np.ascontiguousarray(synthetic_scene(999, 96, 128)[36:68]), k=3, l=8)
    dom = eng_wide.reference_domain(a).to_dict()
    assert dom["same"] is True and dom["calibration"] == "geometry-32x128" and dom["retrieval"] == "frame"
    windowed = Engine.from_index(index, retrieval_fit="window")  # the answer says how the neighbours were found
    a_w, _ = windowed.query(np.ascontiguousarray(synthetic_scene(999, 96, 128)[36:68]), k=3, l=8)
    assert windowed.reference_domain(a_w).to_dict()["retrieval"] == "window" == a_w.retrieval
    assert eng_wide.reference_domain(eng_wide.query(synthetic_scene(999), k=3, l=8)[0]).same is False
    # what it refuses, saying what to give
    rc = _cli("--index", index, "--geometry", "32by128")
    assert rc.returncode != 0 and "--geometry takes a frame size as HxW, height first (e.g. 375x1242)" in rc.stderr
    rc = _cli("--index", index, "--geometry", "32x128", "--images", tmp_path)
    assert (
        rc.returncode != 0
        and "give --images (the camera's frames) or --geometry (its frame size), not both" in rc.stderr
    )


def _wide_fleet(folder: Path, n: int = 24) -> Path:
    folder.mkdir()
    for i in range(n):  # a wide camera's ordinary frames: 4:1 bands of daylight scenes
        Image.fromarray(np.ascontiguousarray(synthetic_scene(500 + i, 96, 128)[36:68])).save(folder / f"f{i:03d}.png")
    return folder


def test_an_add_or_a_remove_measures_a_frames_calibration_again_as_calibrating_the_changed_set_would(
    index: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fleet = _wide_fleet(tmp_path / "fleet")  # 24 frames, fewer than the 32 references
    calibrate(index, fleet, progress=False)
    first = ReferenceIndex(index)
    assert first.manifest["camera_calibration"]["window"] is not None  # the 4:1 band's part of the 4:3 grid
    add_references(index, write_scenes(tmp_path / "new", 4, "placeE", 900), progress=False)
    assert "the camera calibration 'fleet' was measured again on the changed references" in capsys.readouterr().err
    grown = ReferenceIndex(index)  # verified: the carried files are listed, hashed and of the manifest's shapes
    cam = grown.manifest["camera_calibration"]
    assert len(grown) == 36 and (cam["name"], cam["images"], cam["measured_against"]) == ("fleet", 24, 36)
    assert grown.identity["calibration"]["source"] == "frames"  # what /version says of it
    assert grown.identity["calibration"]["measured_against"] == 36
    assert cam["frames_sha256"] == first.manifest["camera_calibration"]["frames_sha256"]
    np.testing.assert_array_equal(grown.confidence, first.confidence)  # the frames' own, not the references'
    # the frames' thumbnails (the gate's frame test for that camera), as a build keeps references': 96 wide
    thumbs = first.camera_thumbnails()
    assert thumbs is not None and thumbs.shape == (24, 24, 96, 3) and cam["thumbnail_size"] == [24, 96]
    np.testing.assert_array_equal(grown.camera_thumbnails(), thumbs)  # carried by the add
    assert not np.array_equal(grown.calibration, first.calibration)  # the new place entered some neighbourhoods
    calibrate(index, fleet, progress=False)  # the frames read again, against the grown set
    again = ReferenceIndex(index)
    for name in ("calibration", "corrections", "confidence"):
        np.testing.assert_array_equal(getattr(grown, name), getattr(again, name), err_msg=name)
    remove_references(index, places=["placeA", "placeE"], progress=False)
    assert "was measured again" in capsys.readouterr().err
    shrunk = ReferenceIndex(index)
    assert len(shrunk) == 24 and shrunk.manifest["camera_calibration"]["measured_against"] == 24
    calibrate(index, fleet, progress=False)
    fresh = ReferenceIndex(index)
    for name in ("calibration", "corrections", "confidence"):
        np.testing.assert_array_equal(getattr(shrunk, name), getattr(fresh, name), err_msg=name)
    # a frames calibration kept without its frames' rows cannot be measured again: it is dropped, saying so
    old_entry = {k: v for k, v in fresh.manifest["camera_calibration"].items() if k != "window"}
    write_camera_calibration(index, [fresh.calibration, fresh.corrections, fresh.confidence], old_entry)
    own = ReferenceIndex(index).reference_null[2].copy()
    remove_references(index, places=["placeB"], progress=False)
    assert "keeps no rows of its frames" in capsys.readouterr().err
    dropped = ReferenceIndex(index)
    assert dropped.camera_calibration is None and len(dropped) == 16 and verify_files(index) == []
    np.testing.assert_array_equal(dropped.confidence, own[8:])  # the references' own confidences again


def test_a_geometry_calibration_is_measured_again_by_an_add_and_a_remove(
    index: Path, refs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    calibrate_geometry(index, (32, 128), progress=False)
    new = write_scenes(tmp_path / "new", 4, "placeE", 900)
    add_references(index, new, progress=False)
    assert "the geometry calibration 'geometry-32x128' was measured again" in capsys.readouterr().err
    grown = ReferenceIndex(index)
    assert verify_files(index) == [] and grown.manifest["camera_calibration"]["name"] == "geometry-32x128"
    # what a build of the whole set calibrated for the same geometry holds, value for value
    both = tmp_path / "both"
    shutil.copytree(refs, both)
    for f in new.iterdir():
        shutil.copy(f, both / f.name)
    net = synthetic_torchscript(tmp_path / "net2")
    fresh = build_index(both, tmp_path / "fresh", str(net), "thumbnail", batch_size=4, progress=False)
    calibrate_geometry(fresh, (32, 128), progress=False)
    want = ReferenceIndex(fresh)
    assert want.calibration.shape == (36,)
    for name in ("calibration", "corrections", "confidence"):
        np.testing.assert_array_equal(getattr(grown, name), getattr(want, name), err_msg=name)
    remove_references(index, places=["placeE"], progress=False)
    shrunk = ReferenceIndex(index)
    assert shrunk.manifest["camera_calibration"]["tested"] == 32
    # removing the added place gives back the set of version 2, and its geometry calibration, value for value
    first = ReferenceIndex(resolve_index(index).parent / "2")
    for name in ("calibration", "corrections", "confidence"):
        np.testing.assert_array_equal(getattr(shrunk, name), getattr(first, name), err_msg=name)


def test_a_frame_an_approximate_search_leaves_short_of_l_is_measured_on_the_exact_neighbours(
    index: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import faiss

    from index_builder import statistics

    calibrate(index, _wide_fleet(tmp_path / "fleet"), progress=False)
    idx = ReferenceIndex(index)
    rows, cam = idx.camera_frame_rows(), idx.manifest["camera_calibration"]
    assert rows is not None
    window = calibration_window(cam)
    assert window is not None  # the 4:1 band's part of the grid
    exact = statistics.frames_null(statistics.FrameRows(*rows), statistics.StoredSet.of_index(idx), window)
    np.testing.assert_array_equal(np.sort(exact[0]), idx.calibration)  # what the calibration stored

    def short_search(descriptors: np.ndarray) -> faiss.Index:  # an approximate index that finds only 5 references
        few = faiss.IndexFlatIP(descriptors.shape[1])
        few.add(np.ascontiguousarray(descriptors[:5], dtype=np.float32))
        return few

    monkeypatch.setattr(statistics, "search_over", short_search)
    patched = statistics.frames_null(statistics.FrameRows(*rows), statistics.StoredSet.of_index(idx), window)
    for got, want in zip(patched, exact, strict=True):
        np.testing.assert_array_equal(got, want)

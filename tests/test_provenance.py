"""Provenance a verify can check: every row records its image's sha256 and source, and `index verify --deep`
recomputes rows from their images and reports a row that is not its own image's (the version a race between
two writers published passes the checksums and must fail this)."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.store.format import MANIFEST, resolve_index, sha256_file, verify_files
from app.store.reader import ReferenceIndex
from index_builder.provenance import TOLERANCE, deep_verify
from tests.conftest import REPO, needs_assets
from tests.helpers import link_frames, synthetic_torchscript, write_scenes

ROW_FILES = ("logits", "coverage", "descriptors", "confidence", "thumbnails")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True)


def _build(images: Path, out: Path, segmenter: str, *extra: str) -> Path:
    rc = _cli("index", "build", "--images", str(images), "--segmenter", segmenter, "--out", str(out), *extra)
    assert rc.returncode == 0, rc.stderr
    return out


def _rehash(version: Path) -> None:
    """What a writer that publishes whatever lies on disk does: the manifest's checksums taken afresh."""
    m = json.loads((version / MANIFEST).read_text())
    m["files"] = {name: sha256_file(version / name) for name in m["files"]}
    (version / MANIFEST).write_text(json.dumps(m))


def _swap_rows(version: Path, i: int, j: int) -> None:
    for name in ROW_FILES:
        arr = np.load(version / f"{name}.npy", mmap_mode="r+")
        arr[[i, j]] = arr[[j, i]]
        arr.flush()
        del arr
    _rehash(version)


@pytest.fixture(scope="module")
def syn(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("provenance")
    net = synthetic_torchscript(root / "net")
    refs = write_scenes(root / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    return {"root": root, "net": net, "refs": refs, "index": _build(refs, root / "index", str(net))}


def test_every_row_records_its_images_sha256_and_source(syn: dict[str, Path]) -> None:
    idx = ReferenceIndex(syn["index"])
    for r in idx.references:
        image = syn["refs"] / r.name
        assert r.sha256 == hashlib.sha256(image.read_bytes()).hexdigest()
        assert r.source == str(image.resolve())
    report = deep_verify(syn["index"], sample=0, progress=False)
    assert report.ok and report.matched == len(idx) == 12 and not report.unreachable and report.unrecorded == 0
    assert all(report.largest[a] <= TOLERANCE[a] for a in report.largest)


def test_a_row_swapped_between_two_references_passes_the_checksums_and_fails_the_deep_verify(
    syn: dict[str, Path], tmp_path: Path
) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(syn["index"], bad)
    refs = ReferenceIndex(bad).references
    _swap_rows(resolve_index(bad), 2, 9)
    assert verify_files(bad) == []  # every checksum matches: this is what a race published unnoticed
    report = deep_verify(bad, sample=0, progress=False)
    assert not report.ok and report.matched == 10
    assert set(report.mismatched) == {refs[2].name, refs[9].name}
    assert report.holds_row_of == {refs[2].name: refs[9].name, refs[9].name: refs[2].name}
    rc = _cli("index", "verify", str(bad), "--deep", "--sample", "0")
    assert rc.returncode == 1
    assert f"FAIL {bad}: {refs[2].name}: its row does not match its image (" in rc.stderr
    assert f"it is the row of {refs[9].name}" in rc.stderr
    assert "OK" in rc.stdout  # the checksums' verdict, said first
    # a sample that misses both rows cannot see them; one that holds either does
    assert _cli("index", "verify", str(bad), "--deep", "--sample", "12").returncode == 1


def test_rows_of_other_images_under_a_versions_names_fail_the_deep_verify(syn: dict[str, Path], tmp_path: Path) -> None:
    """The issue's race: a version whose references.json names its own frames and whose rows are another set's."""
    other = write_scenes(tmp_path / "other", 12, "placeA", 4000)
    theirs = resolve_index(_build(other, tmp_path / "theirs", str(syn["net"])))
    bad = tmp_path / "bad"
    shutil.copytree(syn["index"], bad)
    for name in ROW_FILES:
        shutil.copy(theirs / f"{name}.npy", resolve_index(bad) / f"{name}.npy")
    _rehash(resolve_index(bad))
    assert verify_files(bad) == []
    report = deep_verify(bad, sample=0, progress=False)
    assert report.matched == 0 and len(report.mismatched) == 12
    assert max(d.get("logits", 0) for d in report.mismatched.values()) > 10 * TOLERANCE["logits"]


def test_images_that_moved_or_changed_are_reported(syn: dict[str, Path], tmp_path: Path) -> None:
    moved = tmp_path / "moved"
    shutil.copytree(syn["refs"], moved)
    index = tmp_path / "index"
    _build(moved, index, str(syn["net"]))
    elsewhere = tmp_path / "elsewhere"
    moved.rename(elsewhere)
    rc = _cli("index", "verify", str(index), "--deep", "--sample", "4")
    assert rc.returncode == 1 and "4 of 4 sampled images were not reachable" in rc.stderr and "--images" in rc.stderr
    rc = _cli("index", "verify", str(index), "--deep", "--sample", "0", "--images", str(elsewhere), "--json")
    assert rc.returncode == 0, rc.stderr
    out = json.loads(rc.stdout[rc.stdout.index("{") :])
    assert out["ok"] and out["matched"] == 12 and out["unreachable"] == []
    first = sorted(elsewhere.iterdir())[0]
    first.write_bytes(first.read_bytes()[:-1] + b"\0")  # the image is no longer the one indexed
    report = deep_verify(index, sample=0, images=elsewhere, progress=False)
    assert report.changed == [first.name] and not report.ok


def test_add_and_remove_keep_provenance(syn: dict[str, Path], tmp_path: Path) -> None:
    index = tmp_path / "index"
    shutil.copytree(syn["index"], index)
    new = write_scenes(tmp_path / "new", 3, "placeC", 700)
    assert _cli("index", "add", "--index", str(index), "--images", str(new), "--prefix", "d2/").returncode == 0
    assert _cli("index", "remove", "--index", str(index), "--places", "placeA").returncode == 0
    idx = ReferenceIndex(index)
    added = [r for r in idx.references if r.name.startswith("d2/")]
    assert len(added) == 3 and all(r.source == str((new / r.name[3:]).resolve()) for r in added)
    assert all(r.sha256 == sha256_file(Path(r.source or "")) for r in idx.references)
    assert deep_verify(index, sample=0, progress=False).matched == len(idx) == 9


@needs_assets
def test_real_networks_rows_recompute_within_the_tolerance(camvid: Path, weights_dir: Path, tmp_path: Path) -> None:
    """The tolerance holds the real networks' recomputation with room to spare, and a swap of two frames of one
    drive (the most alike rows there are) is far outside it."""
    refs = link_frames(camvid, tmp_path / "refs", "0006R0_*", 8)
    for seg, desc in (("espnetv2-s0.5-cityscapes", "thumbnail"), ("espnet-camvid", "encoder-grid")):
        index = _build(refs, tmp_path / seg, seg, "--descriptor", desc, "--weights-dir", str(weights_dir))
        report = deep_verify(index, sample=0, weights_dir=weights_dir, progress=False)
        assert report.ok and report.matched == 8
        assert report.largest["logits"] <= TOLERANCE["logits"] / 10  # float16's step: 0.016 measured
        assert report.largest["descriptors"] <= TOLERANCE["descriptors"] / 10
        _swap_rows(resolve_index(index), 3, 4)  # neighbouring frames, one second apart
        report = deep_verify(index, sample=0, weights_dir=weights_dir, progress=False)
        assert (
            len(report.mismatched) == 2
            and report.mismatched[sorted(p.name for p in refs.iterdir())[3]]["logits"] > 10 * TOLERANCE["logits"]
        )

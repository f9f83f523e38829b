"""A versioned index: add and remove equal a build of the changed set, versions roll back, pruning keeps what
is served, and every version says where it came from. Synthetic network and scenes: no assets needed."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.engine import Engine
from app.models.descriptors import ThumbnailDescriptor
from app.store.format import SERVING, StoreError, current_version, verify_files, version_dir
from app.store.locks import served_versions, write_lease
from app.store.reader import ReferenceIndex
from app.store.versions import prune_versions, version_numbers
from index_builder.build import BuildError, build_index
from index_builder.grow import add_references, remove_references, rollback
from index_builder.statistics import Calibration, StoredSet, calibrate_grown
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_segmenter, write_scenes

ROWS = ("logits", "coverage", "descriptors", "confidence", "thumbnails")
SET_WIDE = ("calibration", "corrections", "sigma_ref", "mean_logits")


def _scenes(folder: Path, places: dict[str, int], seed0: int) -> Path:
    for j, (place, n) in enumerate(places.items()):
        write_scenes(folder, n, place, seed0 + 37 * j)
    return folder


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A: eight places of 12 (96 references, several times l = 20, so neighbourhoods are local); B: two new places,
    named to sort after A's (a build of A + B then orders the rows as an add appends them); C: one place whose
    name sorts among A's."""
    root = tmp_path_factory.mktemp("versions")
    a = _scenes(root / "A", {f"place{c}": 12 for c in "ABCDEFGH"}, 0)
    b = _scenes(root / "B", {"placeX": 2, "placeY": 2}, 500)
    c = _scenes(root / "C", {"placeBB": 4}, 900)
    ab, ac = root / "AB", root / "AC"
    for dst, parts in ((ab, (a, b)), (ac, (a, c))):
        for part in parts:
            shutil.copytree(part, dst, dirs_exist_ok=True)
    return {"A": a, "B": b, "C": c, "AB": ab, "AC": ac, "root": root}


def _build(images: Path, out: Path) -> Path:
    return build_index(images, out, "synthetic", seg=synthetic_segmenter(), desc=ThumbnailDescriptor(), progress=False)


def _add(index: Path, images: Path, **kw: Any) -> Path:
    return add_references(index, images, seg=synthetic_segmenter(), desc=ThumbnailDescriptor(), progress=False, **kw)


def _by_name(idx: ReferenceIndex) -> dict[str, dict[str, np.ndarray]]:
    return {r.name: {a: np.asarray(getattr(idx, a)[r.id]) for a in ROWS} for r in idx.references}


def _assert_same_index(x: ReferenceIndex, y: ReferenceIndex, atol: float) -> None:
    rows_x, rows_y = _by_name(x), _by_name(y)
    assert sorted(rows_x) == sorted(rows_y)
    for name, row in rows_x.items():
        for a in ROWS:
            assert np.array_equal(row[a], rows_y[name][a]), (name, a)  # the very bytes a build stores
    assert {r.name: r.place for r in x.references} == {r.name: r.place for r in y.references}
    for a in SET_WIDE:
        got, want = getattr(x, a), getattr(y, a)
        assert got.shape == want.shape, a
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=a)


def _answers(idx_path: Path, seeds: range) -> list[tuple[Any, ...]]:
    """The product's answer to a few queries: the road mask, the neighbours by name, the evidence."""
    eng = Engine(ReferenceIndex(idx_path), synthetic_segmenter(), ThumbnailDescriptor())
    out = []
    for seed in seeds:
        a, r = eng.query(synthetic_scene(seed, 48, 64), k=5, l=20)
        names = [eng.index.references[n.id].name for n in a.neighbours]
        out.append((r.road_mask.tobytes(), names, {c: round(float(v), 9) for c, v in r.extra.items()}))
    return out


def test_add_equals_a_build_of_the_whole_set(sets: dict[str, Path], tmp_path: Path) -> None:
    grown = _build(sets["A"], tmp_path / "grown")
    _add(grown, sets["B"])
    whole = _build(sets["AB"], tmp_path / "whole")
    x, y = ReferenceIndex(grown), ReferenceIndex(whole)
    assert len(x) == 100 and x.version == 2
    # B sorts after A: the same rows in the same order, so every statistic is the same arithmetic
    assert [r.name for r in x.references] == [r.name for r in y.references]
    _assert_same_index(x, y, atol=0.0)
    assert _answers(grown, range(700, 706)) == _answers(whole, range(700, 706))
    done = x.manifest["calibration"]["recomputed"]
    # only the new references and those a newcomer entered the top-l of were calibrated again
    assert done["new"] == 4 and done["recalibrated"] == 4 + done["newcomer_in_top_l"] < 4 + 96 * 3 // 4


def test_an_add_whose_names_interleave_matches_within_float_rounding(sets: dict[str, Path], tmp_path: Path) -> None:
    grown = _build(sets["A"], tmp_path / "grown")
    _add(grown, sets["C"])
    whole = _build(sets["AC"], tmp_path / "whole")
    x, y = ReferenceIndex(grown), ReferenceIndex(whole)
    assert [r.name for r in x.references] != [r.name for r in y.references]  # appended, not sorted in
    # rows exact; the sums run in another order: float64 sums stored as float32 differ at most by rounding
    _assert_same_index(x, y, atol=1e-6)
    assert _answers(grown, range(700, 704)) == _answers(whole, range(700, 704))


def test_remove_equals_a_build_of_what_stays_and_runs_no_network(sets: dict[str, Path], tmp_path: Path) -> None:
    whole = _build(sets["AB"], tmp_path / "whole")
    # the index names a segmenter no registry knows ("synthetic"): a remove that ran a network would fail
    remove_references(whole, places=["placeX"], references=["placeY_0000.png", "99"], progress=False)
    x, y = ReferenceIndex(whole), ReferenceIndex(_build(sets["A"], tmp_path / "a"))
    assert [r.name for r in x.references] == [r.name for r in y.references]
    _assert_same_index(x, y, atol=0.0)
    assert _answers(whole, range(700, 706)) == _answers(tmp_path / "a", range(700, 706))
    v = x.manifest["version"]
    assert (v["parent"], v["operation"], v["removed"], v["added"]) == (1, "remove", 4, 0)
    changes = json.loads((x.path / "changes.json").read_text())
    assert changes["removed"] == ["placeX_0000.png", "placeX_0001.png", "placeY_0000.png", "placeY_0001.png"]


def test_the_calibration_update_recomputes_exactly_the_changed_neighbourhoods(sets: dict[str, Path]) -> None:
    # an oracle by hand: the references whose top-l (other places) a newcomer enters, computed by brute force
    idx = ReferenceIndex(_build(sets["AB"], sets["root"] / "oracle"))
    n_old = 96
    desc = np.asarray(idx.descriptors, np.float64)
    places = np.asarray([r.place for r in idx.references])
    sims = desc @ desc.T
    expect_changed = set()
    for i in range(n_old):
        other = np.flatnonzero(places != places[i])
        old_top = set(sorted((j for j in other if j < n_old), key=lambda j: -sims[i, j])[:20])
        new_top = set(sorted(other, key=lambda j: -sims[i, j])[:20])
        if old_top != new_top:
            expect_changed.add(i)
    rows = idx.statistics_rows()
    assert rows is not None
    old = ReferenceIndex(_build(sets["A"], sets["root"] / "oracle-a")).statistics_rows()
    assert old is not None
    previous = Calibration(old["calibration_rows"], old["calibration_neighbours"], old["calibration_coverages"])
    stored = StoredSet(idx.descriptors, idx.coverage, idx.logits, [r.name for r in idx.references], places,
                       list(idx.fusion_classes))  # fmt: skip
    cal = calibrate_grown(previous, n_old, stored)
    assert cal.report["newcomer_in_top_l"] == len(expect_changed) > 0
    np.testing.assert_array_equal(cal.rows, rows["calibration_rows"])
    np.testing.assert_array_equal(cal.neighbours, rows["calibration_neighbours"])


def test_versions_roll_back_and_report_their_lineage(sets: dict[str, Path], tmp_path: Path) -> None:
    root = _build(sets["A"], tmp_path / "idx")
    _add(root, sets["B"])
    assert version_numbers(root) == [1, 2] and current_version(root) == 2
    v2 = ReferenceIndex(root).manifest
    assert v2["version"]["parent"] == 1 and v2["version"]["operation"] == "add" and v2["version"]["added"] == 4
    assert v2["descriptor"]["sha256"] and v2["segmenter"]["weights_sha256"]
    assert json.loads((version_dir(root, 2) / "changes.json").read_text())["added"][0] == "placeX_0000.png"
    assert rollback(root, 1) == 2
    assert ReferenceIndex(root).version == 1 and len(ReferenceIndex(root)) == 96
    with pytest.raises(BuildError, match="has no version 7; it has: 1, 2"):
        rollback(root, 7)
    # a damaged version is never made current
    f = version_dir(root, 2) / "coverage.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0x01
    f.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match=r"failed verification: coverage\.npy"):
        rollback(root, 2)
    assert current_version(root) == 1
    # an add starts from the current version (1), and refuses a name it already holds
    _add(root, sets["B"])
    assert current_version(root) == 3 and ReferenceIndex(root).manifest["version"]["parent"] == 1
    with pytest.raises(BuildError, match="names the index already holds"):
        _add(root, sets["AB"])
    # the very same add again (a retried job) finds its change current and does nothing
    _add(root, sets["B"])
    assert version_numbers(root) == [1, 2, 3] and current_version(root) == 3
    _add(root, sets["B"], prefix="drive2/")
    assert ReferenceIndex(root).references[-1].name == "drive2/placeY_0001.png"


def test_an_add_refuses_another_network_or_descriptor(sets: dict[str, Path], tmp_path: Path) -> None:
    root = _build(sets["A"], tmp_path / "idx")
    other = synthetic_segmenter()
    other.weights_sha256 = "0" * 64
    with pytest.raises(BuildError, match=r"segmenter's weights .* differ from the index's"):
        add_references(root, sets["B"], seg=other, desc=ThumbnailDescriptor(), progress=False)
    with pytest.raises(BuildError, match=r"descriptor .* differs from the index's"):
        add_references(root, sets["B"], seg=synthetic_segmenter(), desc=ThumbnailDescriptor((16, 16), 8),
                       progress=False)  # fmt: skip
    assert version_numbers(root) == [1]  # nothing written


def test_an_interrupted_add_resumes_to_the_same_version(sets: dict[str, Path], tmp_path: Path) -> None:
    class Failing(ThumbnailDescriptor):
        calls = 0

        def describe_batch(self, images: Any, features: Any = None) -> np.ndarray:
            Failing.calls += 1
            if Failing.calls > 1:
                raise KeyboardInterrupt  # the operator's Ctrl-C after the first new batch
            return super().describe_batch(images, features)

    root = _build(sets["A"], tmp_path / "idx")
    with pytest.raises(KeyboardInterrupt):
        add_references(root, sets["B"], seg=synthetic_segmenter(), desc=Failing(), batch_size=2,
                       checkpoint_every=2, progress=False)  # fmt: skip
    assert current_version(root) == 1 and (root / "versions" / "2.partial").is_dir()
    progress = json.loads((root / "versions" / "2.partial" / "progress.json").read_text())
    assert progress["done"] == 98  # 96 copied, then the first batch of 2
    _add(root, sets["B"], batch_size=2, checkpoint_every=2)
    fresh = _build(sets["A"], tmp_path / "fresh")
    _add(fresh, sets["B"], batch_size=2)
    _assert_same_index(ReferenceIndex(root), ReferenceIndex(fresh), atol=0.0)


def test_a_change_stopped_before_its_switch_is_switched_to_when_run_again(
    sets: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import index_builder.build as build_mod

    root = _build(sets["A"], tmp_path / "idx")
    real_switch = build_mod.set_current

    def killed(*a: Any) -> None:
        raise KeyboardInterrupt  # the process dies after the version's final rename, before CURRENT moves

    monkeypatch.setattr(build_mod, "set_current", killed)
    with pytest.raises(KeyboardInterrupt):
        _add(root, sets["B"])
    assert version_numbers(root) == [1, 2] and current_version(root) == 1  # finished, not switched to
    monkeypatch.setattr(build_mod, "set_current", real_switch)

    class NoNetwork(ThumbnailDescriptor):
        def describe_batch(self, images: Any, features: Any = None) -> np.ndarray:
            raise AssertionError("the change was made again")

    # the same add again: it finds version 2, verifies it and switches, running no network and writing nothing
    add_references(root, sets["B"], seg=synthetic_segmenter(), desc=NoNetwork(), progress=False)
    assert version_numbers(root) == [1, 2] and current_version(root) == 2
    # a remove stopped the same way leaves version 3; another change is not mistaken for it
    with pytest.raises(KeyboardInterrupt):
        monkeypatch.setattr(build_mod, "set_current", killed)
        remove_references(root, references=[ReferenceIndex(root).references[0].name], progress=False)
    monkeypatch.setattr(build_mod, "set_current", real_switch)
    _add(root, sets["B"], prefix="again/")
    assert version_numbers(root) == [1, 2, 3, 4] and current_version(root) == 4
    # a damaged leftover is never switched to: the change is made afresh instead
    rollback(root, 2)
    gone = ReferenceIndex(root).references[0].name
    (root / "versions" / "3" / "coverage.npy").write_bytes(b"damaged")
    remove_references(root, references=[gone], progress=False)
    assert version_numbers(root) == [1, 2, 3, 4, 5] and current_version(root) == 5
    assert gone not in {r.name for r in ReferenceIndex(root).references}


def test_pruning_keeps_the_newest_the_current_and_the_served(sets: dict[str, Path], tmp_path: Path) -> None:
    root = _build(sets["A"], tmp_path / "idx")
    for prefix in ("d2/", "d3/", "d4/"):
        _add(root, sets["B"], prefix=prefix, keep_versions=0)
    assert version_numbers(root) == [1, 2, 3, 4]
    rollback(root, 2)
    write_lease(root, 1)  # this process "serves" version 1
    dead = tmp_path / "dead.json"
    dead.write_text(json.dumps({"version": 3, "host": socket.gethostname(), "pid": 2**22 + 12345}))
    shutil.move(dead, root / SERVING / "dead.json")  # a server that crashed without removing its lease
    assert served_versions(root) == {1: 1}
    assert prune_versions(root, keep=1) == [3]
    assert version_numbers(root) == [1, 2, 4] and current_version(root) == 2
    assert not verify_files(root)


def test_index_commands_show_versions_and_roll_back(sets: dict[str, Path], tmp_path: Path) -> None:
    root = _build(sets["A"], tmp_path / "idx")
    _add(root, sets["B"])

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "app.cli", "index", *args], cwd=REPO, capture_output=True,
                              text=True, timeout=120)  # fmt: skip

    listing = cli("versions", str(root))
    assert listing.returncode == 0, listing.stderr
    lines = listing.stdout.splitlines()
    assert lines[0].startswith("    1 ") and " build " in lines[0] and "96 references, parent None" in lines[0]
    assert lines[1].startswith("*   2 ") and "add       +4 -0  100 references, parent 1" in lines[1]
    done = cli("rollback", "--index", str(root), "--to", "1")
    assert done.returncode == 0 and "current version 1 (was 2)" in done.stdout
    assert json.loads(cli("info", str(root), "--json").stdout)["version"] == 1
    removed = cli("remove", "--index", str(root), "--places", "nowhere")
    assert removed.returncode != 0 and "has no place 'nowhere'" in removed.stderr
    removed = cli("remove", "--index", str(root), "--places", "placeA")
    assert removed.returncode == 0, removed.stderr
    assert "version 3 (remove +0 -12), 84 references" in removed.stdout


def test_a_versions_sheet_shows_exactly_the_thumbnails_it_added(sets: dict[str, Path], tmp_path: Path) -> None:
    from PIL import Image

    from index_builder.sheet import GAP_PX, LABEL_PX, version_sheet

    root = _build(sets["A"], tmp_path / "idx")
    _add(root, sets["B"])  # version 2: the four references of placeX and placeY
    idx = ReferenceIndex(root)
    added = [i for i, r in enumerate(idx.references) if r.place in ("placeX", "placeY")]
    picture, named, total = version_sheet(root, columns=3)
    assert total == 4 and [k for k, _ in named] == [1, 2, 3, 4]
    assert [n for _, n in named] == [idx.references[i].name for i in added]
    assert picture is not None
    th, tw = int(idx.thumbnails.shape[1]), int(idx.thumbnails.shape[2])
    assert picture.size == (3 * (tw + GAP_PX) + GAP_PX, 2 * (th + LABEL_PX + GAP_PX) + GAP_PX)
    pixels = np.asarray(picture)
    for slot, ref_id in enumerate(added):  # each cell is the stored thumbnail, byte for byte
        x, y = GAP_PX + (slot % 3) * (tw + GAP_PX), GAP_PX + (slot // 3) * (th + LABEL_PX + GAP_PX)
        np.testing.assert_array_equal(pixels[y : y + th, x : x + tw], idx.thumbnails[ref_id])
    # the build is version 1: all of its 96 are new; a window of them pages on
    _, named1, total1 = version_sheet(root, number=1, max_frames=10, first=91)
    assert total1 == 96 and [k for k, _ in named1] == [91, 92, 93, 94, 95, 96]
    _, every, total_all = version_sheet(root, every=True, max_frames=500)
    assert total_all == 100 and len(every) == 100
    with pytest.raises(StoreError, match="keeps no version 7; it keeps: 1, 2"):
        version_sheet(root, number=7)

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "app.cli", "index", "sheet", "--index", str(root), *args],
                              cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip

    done = cli("--out", str(tmp_path / "batch.jpg"))
    assert done.returncode == 0, done.stderr
    assert "version 2, references it added 1-4 of 4" in done.stdout and named[0][1] in done.stdout
    with Image.open(tmp_path / "batch.jpg") as im:
        assert im.format == "JPEG" and im.size == (4 * (tw + GAP_PX) + GAP_PX, th + LABEL_PX + 2 * GAP_PX)
    paged = cli("--version", "1", "--max", "50", "--out", str(tmp_path / "v1.png"))
    assert paged.returncode == 0 and "... 46 more: --first 51" in paged.stdout
    bad = cli("--out", str(tmp_path / "batch.gif"))
    assert bad.returncode != 0 and "--out must name a .png, .jpg, .jpeg file" in bad.stderr
    assert not (tmp_path / "batch.gif").exists()

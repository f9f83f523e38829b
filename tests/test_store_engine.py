"""The index builder, the store format and the engine, on real frames (assets) and synthetic scenes (always)."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from app import imaging
from app.core import fusion as fu
from app.core.calibrated import mean_confidence, normalised_entropy, prior_correction
from app.core.methods import DEFAULT
from app.engine import Engine, EngineError
from app.models.descriptors import EncoderGridDescriptor, ThumbnailDescriptor, feature_channels, get_descriptor
from app.models.registry import get_segmenter
from app.models.segmenter import ModelError
from app.store import format as store_format
from app.store import reader as store_reader
from app.store import search as store_search
from app.store.format import StoreError, resolve_index, verify_files
from app.store.reader import ReferenceIndex
from index_builder.build import BuildError, build_index
from research.variants import DOMAIN_BLIND
from tests.conftest import REAL_SEG, REPO, needs_assets
from tests.helpers import synthetic_scene, synthetic_segmenter, synthetic_torchscript, write_scenes
from tests.reliability.report import record

# Variants of the default as values (the engine dispatches on their parts, not their names).
COVERAGE_TRIGGER = replace(DEFAULT, name="coverage-trigger", trigger="coverage")
COVERAGE_ONLY = replace(COVERAGE_TRIGGER, name="coverage-only", confidence_step=False)
EVIDENCE = replace(COVERAGE_TRIGGER, name="evidence", rule="evidence")

SEG = REAL_SEG


#: Every file an index holds besides its manifest (a build with thumbnails and without GT priors).
INDEX_FILES = (
    "logits.npy",
    "coverage.npy",
    "descriptors.npy",
    "sigma_ref.npy",
    "mean_logits.npy",
    "references.json",
    "thumbnails.npy",
    "calibration.npy",
    "corrections.npy",
    "confidence.npy",
    "logit_sums.npy",
    "logit_moments.npy",
    "calibration_rows.npy",
    "calibration_neighbours.npy",
    "calibration_coverages.npy",
)


@needs_assets
def test_real_index_contents(real_index: Path) -> None:
    idx = ReferenceIndex(real_index)
    m = idx.manifest
    assert len(idx) == 20 and m["counts"]["places"] == 2
    assert {r.place for r in idx.references} == {"0006R0", "0016E5"}
    assert [r.name for r in idx.references] == sorted(r.name for r in idx.references)  # sorted ids
    assert idx.logits.dtype == np.float16 and idx.logits.shape == (20, 20, 90, 120)
    assert isinstance(idx.logits, np.memmap)  # memory-mapped, not loaded
    np.testing.assert_allclose(idx.coverage.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(idx.descriptors, axis=1), 1.0, atol=1e-5)
    assert m["segmenter"]["weights_sha256"].startswith("9412a86a")
    assert m["search"]["type"] == "flat"
    assert set(m["files"]) == set(INDEX_FILES)
    # the confidence test's calibration: every reference's mean max-softmax
    assert idx.confidence.shape == (20,) and idx.confidence.dtype == np.float32
    assert 0.5 < idx.confidence.min() <= idx.confidence.max() < 1.0
    assert (idx.sigma_ref > 0).all() and idx.mean_logits.shape == (20, 90, 120)
    assert 0.2 < m["road_coverage"]["mean"] < 0.6
    assert verify_files(real_index) == []
    # the correction test's calibration: each reference's prior correction, defined as a query's is
    assert idx.corrections.shape == idx.calibration.shape == (20,) and "corrections.npy" in m["files"]
    assert np.all(np.diff(idx.corrections) >= 0) and np.abs(idx.corrections).max() <= 1
    ids = [x.id for x in idx.search(np.asarray(idx.descriptors[0]), 19, exclude_ids=[0])]  # 2 places: too few
    own = fu.argmax_labels(np.asarray(idx.logits[0], np.float32))
    tmpl = fu.argmax_labels(fu.template_mean(idx.stored_logits(ids[:5], float32=True)))
    union = fu.union_mask(own, tmpl, [m["road_class"]])
    c0 = prior_correction(own, tmpl, union, idx.coverage[ids].mean(0), 20)
    assert np.isclose(idx.corrections, c0, atol=1e-6).any()


@needs_assets
def test_a_reference_never_retrieves_itself_when_its_place_is_excluded(
    real_index: Path, real_refs: Path, weights_dir: Path
) -> None:
    eng = Engine.from_index(real_index, weights_dir)
    img = imaging.decode(sorted(real_refs.iterdir())[3])  # an 0006R0 frame, id 3
    a = eng.analyse(img, k=2, l=5)
    assert a.neighbours[0].id == 3 and a.neighbours[0].similarity == pytest.approx(1.0, abs=1e-4)
    sims = [n.similarity for n in a.neighbours]
    assert sims == sorted(sims, reverse=True)
    a = eng.analyse(img, k=2, l=5, place="0006R0")
    assert all(n.place != "0006R0" for n in a.neighbours) and 3 not in [n.id for n in a.neighbours]
    with pytest.raises(EngineError, match="only 8 references remain"):
        eng.analyse(img, k=5, l=10, place="0006R0")


@needs_assets
def test_engine_identical_fresh_and_reopened(
    real_index: Path, real_refs: Path, weights_dir: Path, tmp_path: Path
) -> None:
    img = imaging.decode(sorted(real_refs.iterdir())[15])
    fresh = Engine.from_index(real_index, weights_dir)
    a1, r1 = fresh.query(img, method="paper", k=2, l=5, place="0016E5")
    moved = tmp_path / "copy"
    shutil.copytree(real_index, moved)
    reopened = Engine.from_index(moved, weights_dir)
    a2, r2 = reopened.query(img, method="paper", k=2, l=5, place="0016E5")
    assert [n.id for n in a1.neighbours] == [n.id for n in a2.neighbours]
    np.testing.assert_array_equal(r1.labels, r2.labels)
    np.testing.assert_array_equal(r1.omega, r2.omega)
    assert r1.road_mask.shape == img.shape[:2]


@needs_assets
def test_build_resumes_after_kill_to_the_identical_index(
    real_refs: Path, real_index: Path, weights_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "app.cli",
        "index",
        "build",
        "--images",
        str(real_refs),
        "--segmenter",
        SEG,
        "--out",
        str(out),
        "--weights-dir",
        str(weights_dir),
        "--batch-size",
        "4",
        "--checkpoint-every",
        "4",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    progress = out / "versions" / "1.partial" / "progress.json"
    deadline = time.monotonic() + 120
    done = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            done = json.loads(progress.read_text())["done"]
        except (OSError, ValueError, KeyError):
            done = 0
        if done >= 8:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the build finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # no half index where a valid one is expected: no version is finished, nothing is current
    assert not (out / "CURRENT").exists() and not (out / "versions" / "1").exists() and 8 <= done < 20
    rc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    # the reference: the same command uninterrupted (same process settings, so the same float rounding)
    whole = tmp_path / "whole"
    cmd[cmd.index(str(out))] = str(whole)
    assert subprocess.run(cmd, cwd=REPO, capture_output=True).returncode == 0
    a, b = ReferenceIndex(out), ReferenceIndex(whole)
    assert [r.name for r in a.references] == [r.name for r in b.references]
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.logits, b.logits)
    np.testing.assert_array_equal(a.coverage, b.coverage)
    np.testing.assert_array_equal(a.sigma_ref, b.sigma_ref)
    np.testing.assert_array_equal(a.calibration, b.calibration)


@needs_assets
@pytest.mark.parametrize("name", INDEX_FILES)
def test_verify_catches_a_flipped_byte(name: str, real_index: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(real_index, bad)
    f = resolve_index(bad) / name
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    problems = verify_files(bad)
    assert any(p.startswith(name) for p in problems)
    rc = subprocess.run(
        [sys.executable, "-m", "app.cli", "index", "verify", str(bad)], cwd=REPO, capture_output=True, text=True
    )
    assert rc.returncode == 1 and name in rc.stderr
    with pytest.raises(StoreError, match=f"failed verification: {name}"):
        ReferenceIndex(bad)


# ----------------------------------------------------------------------------- synthetic (always run)


@pytest.fixture()
def syn_refs(tmp_path: Path) -> Path:
    root = tmp_path / "refs"
    write_scenes(root, 6, "placeA", 0)
    write_scenes(root, 6, "placeB", 100)
    return root


def _syn_build(refs: Path, out: Path, **kw: object) -> Path:
    seg = synthetic_segmenter()
    return build_index(refs, out, "synthetic", seg=seg, desc=ThumbnailDescriptor(), progress=False, **kw)  # type: ignore[arg-type]


def test_unreadable_files_are_skipped_and_listed(syn_refs: Path, tmp_path: Path) -> None:
    (syn_refs / "placeA_9999.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (syn_refs / "notes.txt").write_text("not an image")
    scene = Image.fromarray(synthetic_scene(4, 48, 64) ^ np.random.default_rng(0).integers(0, 8, (48, 64, 3), np.uint8))
    for fmt, name in (("PNG", "placeA_9998.png"), ("JPEG", "placeA_9997.jpg")):
        buf = io.BytesIO()
        scene.save(buf, format=fmt)
        (syn_refs / name).write_bytes(buf.getvalue()[: len(buf.getvalue()) * 2 // 3])  # cut off
    buf = io.BytesIO()
    scene.save(buf, format="PNG")
    damaged = bytearray(buf.getvalue())
    damaged[len(damaged) // 2] ^= 0xFF  # one byte inside the pixel data
    (syn_refs / "placeA_9996.png").write_bytes(bytes(damaged))
    out = _syn_build(syn_refs, tmp_path / "idx")
    m = ReferenceIndex(out).manifest
    assert m["counts"]["references"] == 12 and m["counts"]["skipped"] == 5
    assert {s["name"] for s in m["skipped"]} == {"placeA_9999.png", "placeA_9998.png", "placeA_9997.jpg",
                                                 "placeA_9996.png", "notes.txt"}  # fmt: skip
    assert all(s["reason"] for s in m["skipped"])


def test_empty_folder_and_bad_labels_are_clear_errors(syn_refs: Path, tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(BuildError, match="holds no files"):
        _syn_build(tmp_path / "empty", tmp_path / "idx")
    labels = tmp_path / "labels"
    labels.mkdir()
    for f in syn_refs.iterdir():
        Image.fromarray(np.zeros((48, 64), np.uint8)).save(labels / f.name)
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(labels / "placeB_0003.png")
    with pytest.raises(BuildError, match="is 10x10, its image is 64x48"):
        _syn_build(syn_refs, tmp_path / "idx", labels=labels, gt_priors=True)
    Image.fromarray(np.full((48, 64), 7, np.uint8)).save(labels / "placeB_0003.png")
    with pytest.raises(BuildError, match=r"outside the class set 0\.\.3"):
        _syn_build(syn_refs, tmp_path / "idx", labels=labels, gt_priors=True)
    assert not (tmp_path / "idx").exists()


def test_gt_priors_paint_labels_with_class_means(syn_refs: Path, tmp_path: Path) -> None:
    seg = synthetic_segmenter()
    labels = tmp_path / "labels"
    labels.mkdir()
    for f in syn_refs.iterdir():
        lab = seg.logits(imaging.decode(f)).argmax(0).astype(np.uint8)  # labels = the network's own argmax
        Image.fromarray(lab).save(labels / f.name)
    out = _syn_build(syn_refs, tmp_path / "idx", labels=labels, gt_priors=True, store_resolution=(48, 64))
    idx = ReferenceIndex(out)
    assert idx.gt_logits is not None and idx.gt_logits.shape == idx.logits.shape
    lab0 = imaging.load_label(labels / idx.references[0].name)
    agree = (np.asarray(idx.gt_logits[0], np.float32).argmax(0) == lab0).mean()
    assert agree > 0.95


def test_stored_logits_in_the_order_asked_as_stored_or_decoded(syn_refs: Path, tmp_path: Path) -> None:
    idx = ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx"))
    ids = [7, 2, 11, 0]  # not sorted: the rows come back in this order
    half = idx.stored_logits(ids)
    full = idx.stored_logits(ids, float32=True)
    assert half.dtype == np.float16 and full.dtype == np.float32 and full.shape == half.shape
    np.testing.assert_array_equal(full, half.astype(np.float32))  # the same values, decoded
    np.testing.assert_array_equal(half[1], np.asarray(idx.logits[2]))
    with pytest.raises(StoreError, match="ground-truth priors"):
        idx.stored_logits(ids, gt=True, float32=True)


def test_synthetic_engine_end_to_end(syn_refs: Path, tmp_path: Path) -> None:
    out = _syn_build(syn_refs, tmp_path / "idx")
    eng = Engine(ReferenceIndex(out), synthetic_segmenter(), ThumbnailDescriptor())
    img = imaging.decode(sorted(syn_refs.iterdir())[0])
    for method in ("base", "dataset-avg", "prior", "paper", "paper-literal", "prior+query"):
        a, r = eng.query(img, method=method, k=2, l=4, place="placeA")
        assert r.road_mask.shape == img.shape[:2]
        assert all(n.place == "placeB" for n in a.neighbours)
    with pytest.raises(EngineError, match="need 1 <= k < l"):
        eng.query(img, k=4, l=4)
    with pytest.raises(EngineError, match="unknown method"):
        eng.query(img, method="magic", k=2, l=4)


def test_an_index_too_small_for_its_tests_says_so_and_answers_with_the_network(syn_refs: Path, tmp_path: Path) -> None:
    eng = Engine(ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx")), synthetic_segmenter(), ThumbnailDescriptor())
    assert eng.null_sizes() == {"coverage": 12, "correction": 12, "confidence": 12}
    assert not eng.tests_can_fire  # p never drops below 1/13 > 0.05
    img = imaging.decode(sorted(syn_refs.iterdir())[0])
    a, r = eng.query(img, k=2, l=4, place="placeA")
    assert np.array_equal(r.labels, eng.query_labels(a))  # so the default's answer is the network's own
    assert Engine(eng.index, eng.segmenter, eng.descriptor, alpha=0.1).tests_can_fire  # 1/13 < 0.1


def test_a_normal_querys_template_road_is_formed_only_when_asked(syn_refs: Path, tmp_path: Path) -> None:
    eng = Engine(ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx")), synthetic_segmenter(), ThumbnailDescriptor())
    img = imaging.decode(sorted(syn_refs.iterdir())[0])
    a, r = eng.query(img, COVERAGE_TRIGGER, k=2, l=4, place="placeA")
    assert r.extra["prior_weight"] == 0.0 and "template" not in a.timings_ms  # the answer built no template
    assert r.template_road is None and r.template_road_later is not None
    road = r.template_road_mask()
    assert road is not None and road.shape == img.shape[:2] and road.dtype == bool
    assert r.template_road is road and r.template_road_later is None  # formed once
    # the stored-resolution template's road, enlarged: it agrees with the full template's almost everywhere
    prior = eng.apply(a, "prior").template_road_mask()
    assert prior is not None and (prior == road).mean() > 0.9
    assert eng.apply(a, "base").template_road_mask() is None
    # the default's correction test needs the template's labels: it is built, and its road comes with it
    a2, r2 = eng.query(img, k=2, l=4, place="placeA")
    assert r2.extra["prior_weight"] == 0.0 and "correction_p_value" in r2.extra and "template" in a2.timings_ms
    assert r2.template_road is not None and np.array_equal(r2.template_road, prior)


def test_the_confidence_test_fuses_a_passing_query_per_pixel(syn_refs: Path, tmp_path: Path) -> None:
    idx = ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx"))
    eng = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor())
    img = imaging.decode(sorted(syn_refs.iterdir())[0])
    a, r = eng.query(img, k=2, l=4, place="placeA")
    # the query is reference 0's own image: its confidence is the one the build stored for it
    assert idx.references[0].name == sorted(syn_refs.iterdir())[0].name
    assert eng.query_confidence(a) == pytest.approx(float(idx.confidence[0]), rel=1e-6)
    assert eng.query_confidence(a) == pytest.approx(mean_confidence(a.query_logits, 4))
    n = idx.confidence.size
    p_conf = r.extra["confidence_p_value"]
    assert r.extra["prior_weight"] == 0.0 and p_conf > 1.5 / (n + 1)  # a reference's own frame: ordinary
    # references all surer than this query: the same query now fails the confidence test
    idx.confidence = np.ones(n)
    a2, r2 = eng.query(img, k=2, l=4, place="placeA")
    assert r2.extra["confidence_p_value"] == pytest.approx(1 / (n + 1)) and r2.extra["p_value"] >= 0.05
    assert 0.0 < r2.extra["prior_weight"] <= 1.0 and "template" in a2.timings_ms
    assert r2.template_road is not None
    # the picture of the weights: the network's normalised entropy inside the road union, 0 outside
    union = fu.union_mask(eng.query_labels(a2), eng.template_labels(a2, False), [eng.road])
    w = r2.prior_weight_map()
    assert w is not None and w.shape == img.shape[:2] and not w[~union].any()
    q2 = a2.query_logits.reshape(a2.query_logits.shape[0], -1)[:, union.reshape(-1)]
    np.testing.assert_allclose(w[union], normalised_entropy(q2))
    assert float(w[union].mean()) == pytest.approx(r2.extra["prior_weight"], rel=1e-5)
    kept = r.prior_weight_map()
    assert kept is not None and not kept.any()  # a query left as it is: weight 0 everywhere
    assert eng.apply(a2, "paper").prior_weight_map() is None
    # the ablations run no confidence test: the previous default leaves the query as it is
    assert "confidence_p_value" not in eng.apply(a2, EVIDENCE).extra
    prev = eng.apply(a2, COVERAGE_ONLY)
    assert "confidence_p_value" not in prev.extra and prev.extra["prior_weight"] == 0.0
    assert np.array_equal(prev.labels, r.labels)
    off = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), confidence_test=False)  # SIMPLACE_CONFIDENCE_TEST
    _, r3 = off.query(img, k=2, l=4, place="placeA")
    assert "confidence_p_value" not in r3.extra and r3.extra["prior_weight"] == 0.0
    assert np.array_equal(r3.labels, r.labels)
    # with the coverage test as the trigger (the previous default), a query that fails it takes the least
    # weight: its confidence is never measured
    idx.calibration = np.zeros_like(idx.calibration)  # every reference matched its neighbours exactly
    loose = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), alpha=0.1)  # 12 references reach 1/13
    a4, r4 = loose.query(img, COVERAGE_TRIGGER, k=2, l=4, place="placeA")
    assert r4.extra["p_value"] < 0.1 and r4.extra["prior_weight"] > 0.0
    assert "confidence_p_value" not in r4.extra and a4._query_confidence is None
    # the default asks whether the prior explains the deviation: it does no more than for the references,
    # so the query goes to the confidence test (which fails, the references being surer)
    _, r5 = loose.query(img, k=2, l=4, place="placeA")
    assert r5.extra["p_value"] < 0.1 and r5.extra["correction_p_value"] >= 0.1
    assert r5.extra["confidence_p_value"] == pytest.approx(1 / (n + 1))
    # references the prior never corrects: this query's correction is significant, and the least weight used
    idx.corrections = np.full_like(idx.corrections, -1.0)
    _, r6 = loose.query(img, k=2, l=4, place="placeA")
    assert r6.extra["correction_p_value"] < 0.1 and "confidence_p_value" not in r6.extra
    assert r6.extra["prior_weight"] == pytest.approx(r4.extra["prior_weight"])
    assert np.array_equal(r6.labels, r4.labels)


def test_fusion_classes_extend_the_update_to_sky(syn_refs: Path, tmp_path: Path) -> None:
    road_only = ReferenceIndex(_syn_build(syn_refs, tmp_path / "road"))
    both = ReferenceIndex(_syn_build(syn_refs, tmp_path / "both", fusion_classes=["sky"]))  # road comes first
    assert road_only.fusion_classes == (0,) and both.fusion_classes == (0, 2)
    assert both.manifest["fusion_classes"] == [0, 2]
    # the calibration is made with the classes the fusion updates: a sky-aware union corrects differently
    assert not np.array_equal(road_only.corrections, both.corrections)
    img = imaging.decode(sorted(syn_refs.iterdir())[3])  # its template disagrees with it about the sky
    results = {}
    for name, idx in (("road", road_only), ("both", both)):
        eng = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor())
        a = eng.analyse(img, 2, 4, place="placeA")
        a_q, a_s = eng.query_labels(a), eng.template_labels(a, False)
        r = eng.apply(a, "paper")
        union = fu.union_mask(a_q, a_s, eng.targets)
        assert np.array_equal(r.labels[~union], a_q[~union])  # only the union is updated
        assert np.array_equal(r.road_mask, r.labels == 0)  # the mask is the road's, whatever else is fused
        results[name] = (r.labels, a_q, a_s)
        # the default, made to use the prior (no reference is corrected at all), updates the same union
        idx.calibration, idx.corrections = np.zeros_like(idx.calibration), np.full_like(idx.corrections, -1.0)
        d = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), alpha=0.1).apply(a, "prior+query")
        assert d.extra["prior_weight"] > 0 and np.array_equal(d.labels[~union], a_q[~union])
    lab_road, a_q, a_s = results["road"]
    lab_both = results["both"][0]
    sky_only = ((a_q == 2) | (a_s == 2)) & ~((a_q == 0) | (a_s == 0))
    assert sky_only.any() and np.array_equal(lab_road[sky_only], a_q[sky_only])  # road only: sky left alone
    assert not np.array_equal(lab_both[sky_only], a_q[sky_only])  # road + sky: the prior reaches the sky
    with pytest.raises(BuildError, match="'sea' is not a class of the segmenter; it has road, building, sky, void"):
        _syn_build(syn_refs, tmp_path / "bad", fusion_classes=["sea"])
    both = resolve_index(tmp_path / "both")
    m = json.loads((both / "manifest.json").read_text())
    m["fusion_classes"] = [2, 0]
    (both / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreError, match=r"fusion_classes \[2, 0\] must list class indices with the road class first"):
        ReferenceIndex(tmp_path / "both", verify=False)


def test_an_index_of_the_previous_format_asks_for_a_rebuild(syn_refs: Path, tmp_path: Path) -> None:
    out = resolve_index(_syn_build(syn_refs, tmp_path / "idx"))
    m = json.loads((out / "manifest.json").read_text())
    m["format_version"] = 1
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreError, match="format version 1; this build reads versions 3 and 4: rebuild the index"):
        ReferenceIndex(out)


def test_exact_search_is_built_from_the_descriptors_and_only_approximate_search_is_stored(
    syn_refs: Path, tmp_path: Path
) -> None:
    flat = resolve_index(_syn_build(syn_refs, tmp_path / "flat"))
    assert not (flat / "search.faiss").exists()  # an IndexFlatIP is its descriptors: not stored twice
    idx = ReferenceIndex(flat)
    d = np.asarray(idx.descriptors)
    assert idx.search_index.ntotal == len(d) == 12
    for q in d[[0, 7]]:
        want = np.argsort(-(d @ q), kind="stable")[:5]  # brute force: the exact top 5 by inner product
        assert [n.id for n in idx.search(q, 5)] == want.tolist()
    # format 3 stored the exact index too: such an index is still read, and from its own file
    old = tmp_path / "old"
    shutil.copytree(flat, old)
    store_format.faiss.write_index(store_search.build_search_index(d, "flat"), str(old / "search.faiss"))
    m = json.loads((old / "manifest.json").read_text())
    m["format_version"] = 3
    m["files"]["search.faiss"] = store_format.sha256_file(old / "search.faiss")
    (old / "manifest.json").write_text(json.dumps(m))
    assert verify_files(old) == []
    q = d[3]
    assert [(n.id, n.similarity) for n in ReferenceIndex(old).search(q, 5)] == [
        (n.id, n.similarity) for n in idx.search(q, 5)
    ]
    # an approximate index is stored (it is trained and linked, not rebuilt in a moment): its file must be there
    hnsw = resolve_index(_syn_build(syn_refs, tmp_path / "hnsw", search="hnsw"))
    assert (hnsw / "search.faiss").is_file()
    (hnsw / "search.faiss").unlink()
    assert verify_files(hnsw) == ["search.faiss: missing"]
    m = json.loads((hnsw / "manifest.json").read_text())
    del m["files"]["search.faiss"]
    (hnsw / "manifest.json").write_text(json.dumps(m))
    assert verify_files(hnsw) == ["search.faiss: missing (a hnsw search is stored, not rebuilt)"]


def test_partial_build_is_not_an_index(syn_refs: Path, tmp_path: Path) -> None:
    (tmp_path / "idx" / "versions" / "1.partial").mkdir(parents=True)
    with pytest.raises(StoreError, match=r"unfinished build is in .*1\.partial: run the same build command again"):
        ReferenceIndex(tmp_path / "idx")
    (tmp_path / "old.partial").mkdir()  # a build from before versions left its partial folder beside the index
    with pytest.raises(StoreError, match="unfinished build"):
        ReferenceIndex(tmp_path / "old")


def test_full_disk_is_a_clear_error(syn_refs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from app.store import writer

    def full(fd: int, offset: int, size: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(writer.os, "posix_fallocate", full)
    with pytest.raises(BuildError, match=r"disk .* is full") as err:
        _syn_build(syn_refs, tmp_path / "idx")
    assert not (tmp_path / "idx" / "CURRENT").exists() and not (tmp_path / "idx" / "versions" / "1").exists()
    record("faults: full disk during the build", {"outcome": str(err.value)[:160], "index left at --out": "none"})


def test_descriptor_names_are_checked(weights_dir: Path) -> None:
    seg = get_segmenter(SEG, weights_dir)
    with pytest.raises(Exception, match="valid names: thumbnail, encoder-grid"):
        get_descriptor("netvlad", seg)


def test_auto_search_type_follows_size_and_replica_memory() -> None:
    from app.store.search import choose_search

    assert choose_search(100_000, dim=3072) == "flat"  # 1.2 GB of raw thumbnail descriptors: exact
    assert choose_search(200_000, dim=256) == "hnsw"
    assert choose_search(400_000, dim=3072) == "ivfpq"  # 4.9 GB of raw vectors per replica: compressed
    assert choose_search(3_000_000, dim=64) == "ivfpq"
    assert choose_search(10, "hnsw", dim=3072) == "hnsw"  # an explicit request wins
    with pytest.raises(StoreError, match="search type"):
        choose_search(10, "annoy")


def test_search_effort_is_set_on_opening_and_reported(syn_refs: Path, tmp_path: Path) -> None:
    hnsw = ReferenceIndex(_syn_build(syn_refs, tmp_path / "hnsw", search="hnsw"))
    assert hnsw.identity["search"] == "hnsw" and hnsw.identity["search_effort"] == 512  # as built
    raised = ReferenceIndex(tmp_path / "hnsw", search_effort=2048)
    assert raised.search_index.hnsw.efSearch == 2048 and raised.identity["search_effort"] == 2048
    q = np.asarray(hnsw.descriptors[0])
    assert [n.id for n in raised.search(q, 4)] == [n.id for n in hnsw.search(q, 4)]  # 12 references: exact
    flat = ReferenceIndex(_syn_build(syn_refs, tmp_path / "flat"), search_effort=64)
    assert flat.identity["search_effort"] is None  # exact search has no knob
    with pytest.raises(StoreError, match="at least 1"):
        ReferenceIndex(tmp_path / "hnsw", search_effort=0)


def test_large_hnsw_indexes_search_harder(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.store import search as store

    x = np.random.default_rng(0).normal(size=(300, 8)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    assert store.search_effort(store.build_search_index(x, "hnsw")) == store.HNSW_EF_SEARCH
    monkeypatch.setattr(store, "HNSW_LARGE_FROM", 299)  # 300 references now count as large
    assert store.search_effort(store.build_search_index(x, "hnsw")) == store.HNSW_EF_SEARCH_LARGE == 2048


def test_memory_benchmark_writes_an_index_the_service_opens(tmp_path: Path) -> None:
    """The replica-memory benchmark writes its synthetic index through the store: it must keep up with the format."""
    out = tmp_path / "memory.json"
    script = Path(__file__).resolve().parents[1] / "benchmarks/performance/replica_memory.py"
    run = subprocess.run([sys.executable, str(script), "--sizes", "300", "--dim", "16", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    row = json.loads(out.read_text())["sizes"]["300"]
    assert row["index_on_disk_mb"] > 0 and row["descriptor_bytes"] == 64


# ----------------------------------------------------------------------------- checksums (synthetic)


@pytest.fixture(scope="module")
def syn_index_once(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("syn-verify")
    refs = write_scenes(root / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    return resolve_index(_syn_build(refs, root / "idx"))  # the version folder: an index folder of its own


@pytest.mark.parametrize("name", INDEX_FILES)
def test_every_file_of_an_index_is_checksummed(name: str, syn_index_once: Path, tmp_path: Path) -> None:
    # every file the store writes, the three calibration files included, is refused when one byte changes
    assert sorted(INDEX_FILES) == sorted(p.name for p in syn_index_once.iterdir() if p.name != "manifest.json")
    bad = tmp_path / "bad"
    shutil.copytree(syn_index_once, bad)
    f = bad / name
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    assert verify_files(bad) == [f"{name}: sha256 differs from the manifest (file changed or corrupt)"]
    with pytest.raises(StoreError, match=f"failed verification: {name}"):
        ReferenceIndex(bad)


def test_a_file_the_manifest_does_not_list_is_refused(syn_index_once: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(syn_index_once, bad)
    np.save(bad / "extra.npy", np.zeros(3))
    assert verify_files(bad) == ["extra.npy: not listed in the manifest"]
    with pytest.raises(StoreError, match=r"extra\.npy: not listed in the manifest"):
        ReferenceIndex(bad)
    (bad / "extra.npy").unlink()
    (bad / "confidence.npy").unlink()
    assert verify_files(bad) == ["confidence.npy: missing"]


# ----------------------------------------------------------------------------- which references form what


def test_the_template_and_coverages_come_from_exactly_the_top_k_and_top_l(tmp_path: Path) -> None:
    # An index of scenes that differ (sky heights, road widths) so that any other choice of references
    # changes the answer; the oracle is computed here from the stored arrays and torch's own resize.
    import torch
    from torch.nn import functional as F

    refs = write_scenes(tmp_path / "refs", 8, "placeA", 0)
    write_scenes(refs, 8, "placeB", 300)
    write_scenes(refs, 8, "placeC", 600)
    index = ReferenceIndex(_syn_build(refs, tmp_path / "idx"))
    eng = Engine(index, synthetic_segmenter(), ThumbnailDescriptor())
    img = synthetic_scene(4242, 60, 80)
    k, l = 3, 9
    a = eng.analyse(img, k, l, place="placeA")
    ids = [n.id for n in a.neighbours]
    assert len(ids) == l and len(set(ids)) == l
    r = eng.apply(a, "prior")
    cov = index.coverage.astype(np.float64)
    np.testing.assert_allclose(r.coverage_k, cov[ids[:k]].mean(0), rtol=0, atol=1e-7)
    np.testing.assert_allclose(r.coverage_l, cov[ids].mean(0), rtol=0, atol=1e-7)
    # the choices a wiring slip would make give other numbers here (so the checks above can fail)
    assert np.abs(cov[ids[: k + 1]].mean(0) - cov[ids[:k]].mean(0)).max() > 1e-4
    assert np.abs(cov[ids[: l - 1]].mean(0) - cov[ids].mean(0)).max() > 1e-4
    stored = torch.from_numpy(np.asarray(index.logits[sorted(ids[:k])], dtype=np.float32))
    big = F.interpolate(stored.mean(0, keepdim=True), size=(60, 80), mode="bilinear", align_corners=False)[0]
    want = big.argmax(0).numpy()
    assert (r.labels == want).mean() >= 0.999  # float ties aside
    every = torch.from_numpy(np.asarray(index.logits[sorted(ids)], dtype=np.float32)).mean(0, keepdim=True)
    other = F.interpolate(every, size=(60, 80), mode="bilinear", align_corners=False)[0].argmax(0).numpy()
    assert (other != want).mean() > 0.01  # a template of all l would be told apart


def test_from_index_loads_what_the_index_names_and_passes_each_setting_on(tmp_path: Path) -> None:
    refs = write_scenes(tmp_path / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    net = synthetic_torchscript(tmp_path / "net")
    index = build_index(refs, tmp_path / "idx", str(net), "thumbnail", progress=False)
    eng = Engine.from_index(index, exclusion_radius_m=42.0, alpha=0.1, confidence_test=False, retrieval_fit="window")
    assert (eng.exclusion_radius_m, eng.alpha, eng.confidence_test, eng.retrieval_fit) == (42.0, 0.1, False, "window")
    assert eng.segmenter.name == "colournet" and eng.descriptor.name == "thumbnail"
    assert Engine.from_index(index).confidence_test is True  # the default runs the confidence test
    # verification is on unless turned off: a changed byte is refused, and opens when asked not to check
    f = resolve_index(index) / "coverage.npy"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(StoreError, match=r"failed verification: coverage\.npy"):
        Engine.from_index(index)
    assert len(Engine.from_index(index, verify=False).index) == 12
    data[-1] ^= 0x01
    f.write_bytes(bytes(data))
    # without the build's own settings, the manifest's names are used: a TorchScript network's name is not
    # a registry entry nor a file, and the error says so
    m = json.loads((resolve_index(index) / "manifest.json").read_text())
    m["build_settings"].pop("segmenter")
    (resolve_index(index) / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(EngineError, match="built with segmenter 'colournet', which is neither a registry name"):
        Engine.from_index(index)


def test_faiss_keeps_its_own_threads_after_the_service_loads_an_index(tmp_path: Path) -> None:
    # from_index holds BLAS to the computation's threads (SIMPLACE_TORCH_THREADS); FAISS ships its own
    # OpenBLAS, an OpenMP build, so that limit resizes FAISS's OpenMP pool as well. The service's engine
    # factory gives FAISS its own SIMPLACE_FAISS_THREADS back.
    import faiss
    from threadpoolctl import threadpool_limits

    from app.main import default_engine_factory
    from app.settings import Settings

    refs = write_scenes(tmp_path / "refs", 4, "placeA", 0)
    write_scenes(refs, 4, "placeB", 100)
    net = synthetic_torchscript(tmp_path / "net")
    index = build_index(refs, tmp_path / "idx", str(net), "thumbnail", progress=False)
    with threadpool_limits(limits=None):  # every pool's size restored on the way out
        faiss.omp_set_num_threads(2)
        s = Settings(auth="off", torch_threads=1, faiss_threads=2, verify_index=False, retrieval_fit="window")
        assert default_engine_factory(s)(index).retrieval_fit == "window"  # the service's setting reaches the engine
        assert faiss.omp_get_max_threads() == 2


class _TinyNet(torch.nn.Module):
    """A built-in network's stand-in: 3 classes from one convolution, and its input as the features."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 3, 1)

    def forward_with_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.conv(x), x


def test_from_index_builds_a_registry_network_as_the_index_recorded_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a registry network (weights read from the weights folder, hash-checked), indexed at a working scale of
    # its own and with the encoder-grid descriptor: from_index must pass each of them, and the caller's
    # threads, device/runtime and reference fit, on to what it builds
    from app.models import registry
    from app.models.batching import BatchingForward
    from app.models.runtime import Execution
    from app.models.segmenter import Preprocessing
    from app.models.weights import WeightsError, WeightsFile, sha256_of

    torch.manual_seed(0)
    weights = tmp_path / "weights"
    weights.mkdir()
    torch.save(_TinyNet().state_dict(), weights / "tiny.pth")
    entry = registry.ModelEntry(
        name="tiny",
        build=_TinyNet,
        weights=WeightsFile("tiny.pth", "https://weights.invalid/tiny.pth", sha256_of(weights / "tiny.pth")),
        class_names=("road", "building", "sky"),
        road_class=0,
        void_class=None,
        preprocessing=Preprocessing(mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25), stride=8, short_side=40),
    )
    monkeypatch.setitem(registry.ENTRIES, "tiny", entry)
    monkeypatch.setenv("SIMPLACE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SIMPLACE_WEIGHTS_DIR", raising=False)
    refs = write_scenes(tmp_path / "refs", 4, "placeA", 0)
    write_scenes(refs, 4, "placeB", 100)
    index = build_index(refs, tmp_path / "idx", "tiny", "encoder-grid", weights_dir=weights, progress=False,
                        input_short_side=24)  # fmt: skip
    shutil.rmtree(tmp_path / "cache")  # the build remembered the file: forget it, so only the folder has it
    torch.set_num_threads(2)
    blas_limits: list[tuple[object, ...]] = []  # recorded, not read back: which BLAS libraries load varies by machine
    monkeypatch.setattr("app.engine.threadpool_limits", lambda *a, **kw: blas_limits.append((*a, *kw.values())))
    try:
        eng = Engine.from_index(index, weights, threads=1, reference_fit="stretch",
                                execution=Execution(runtime="eager", batch_max=2))  # fmt: skip
        assert torch.get_num_threads() == 1
        assert blas_limits == [(1, "blas")]  # every BLAS too (read back in a fresh process below)
    finally:
        torch.set_num_threads(1)
    assert eng.segmenter.name == "tiny" and eng.segmenter.preprocessing.short_side == 24  # the index's scale
    assert isinstance(eng.segmenter.forward_fn, BatchingForward)  # the execution asked for
    assert eng.descriptor.name == "encoder-grid" and eng.reference_fit == "stretch"
    assert eng.descriptor.dim == ReferenceIndex(index).manifest["counts"]["descriptor_dim"]
    # the weights came from the folder given (the URL does not resolve): elsewhere, with the cache gone, none
    shutil.rmtree(tmp_path / "cache")
    with pytest.raises(WeightsError, match=r"tiny\.pth was not found"):
        Engine.from_index(index, tmp_path / "elsewhere")
    # without the build's own names, the manifest's are used (both are registry names here)
    m = json.loads((resolve_index(index) / "manifest.json").read_text())
    m["build_settings"].pop("segmenter")
    m["build_settings"].pop("descriptor")
    (resolve_index(index) / "manifest.json").write_text(json.dumps(m))
    again = Engine.from_index(index, weights, verify=False)
    assert (again.segmenter.name, again.descriptor.name) == ("tiny", "encoder-grid")


@needs_assets
def test_every_blas_reads_the_threads_asked_for_once_the_engine_is_open(real_index: Path, weights_dir: Path) -> None:
    # In a fresh process, so that which libraries are loaded is the engine's doing alone: SciPy's BLAS is
    # loaded while the fusion's kernels compile, so a limit set before that would leave it at the core count.
    code = (
        "import json, sys\n"
        "from threadpoolctl import threadpool_info\n"
        "from app.engine import Engine\n"
        "Engine.from_index(sys.argv[1], sys.argv[2], threads=1)\n"
        "print(json.dumps({p['filepath']: p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas'}))\n"
    )
    run = subprocess.run([sys.executable, "-c", code, str(real_index), str(weights_dir)], cwd=REPO,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr
    blas = json.loads(run.stdout.strip().splitlines()[-1])
    assert any("scipy_openblas-" in path for path in blas), blas  # SciPy's own BLAS is among them
    assert set(blas.values()) == {1}, blas


def test_a_query_of_another_geometry_is_not_fused_on_coverage_evidence_alone(syn_refs: Path, tmp_path: Path) -> None:
    idx = ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx"))
    m = idx.manifest
    assert m["reference_size"] == [48, 64] and idx.reference_aspect == pytest.approx(64 / 48)
    eng = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), alpha=0.1)  # 12 references reach 1/13
    idx.corrections = np.full_like(idx.corrections, -1.0)  # the prior never corrects a reference: it explains any query
    scene = imaging.decode(sorted(syn_refs.iterdir())[0])
    same, r_same = eng.query(scene, k=2, l=4, place="placeA")
    assert eng.reference_domain(same).same and r_same.extra["correction_p_value"] < 0.1
    assert r_same.extra["prior_weight"] > 0.0  # the references' geometry: the correction test uses the prior
    wide = np.ascontiguousarray(scene[16:32])  # a 4:1 band of the same scene: another camera's geometry
    idx.confidence = np.zeros_like(idx.confidence)  # every reference less sure: the confidence test cannot fire
    a, r = eng.query(wide, k=2, l=4, place="placeA")
    dom = eng.reference_domain(a)
    assert not dom.same and dom.query_aspect == pytest.approx(4.0) and dom.to_dict()["evidence"] == "network only"
    assert "aspect 4" in dom.reasons[0]
    # the same evidence that fused the scene above is there, and is not used: the query is the network's own
    blind = eng.apply(a, DOMAIN_BLIND)
    assert blind.extra["correction_p_value"] < 0.1 and blind.extra["prior_weight"] > 0.0
    assert r.extra["prior_weight"] == 0.0 and "correction_p_value" not in r.extra
    assert np.array_equal(r.labels, eng.query_labels(a))
    assert r.extra["confidence_p_value"] == 1.0
    # the network's own evidence still holds: less confident than every reference, it is fused per pixel
    idx.confidence = np.ones_like(idx.confidence)
    a2, r2 = eng.query(wide, k=2, l=4, place="placeA")
    assert r2.extra["confidence_p_value"] == pytest.approx(1 / (idx.confidence.size + 1))
    assert 0.0 < r2.extra["prior_weight"] <= 1.0 and r2.prior_weight_map() is not None
    # the template is the references' centred band of the query's aspect (12 x 16 stored: rows 4..7), resized
    mean = fu.template_mean(idx.stored_logits([n.id for n in a2.top_k], float32=True))
    assert idx.manifest["store_resolution"] == [12, 16]
    np.testing.assert_array_equal(eng.template(a2).dense(), fu.ResizedLogits(mean[:, 4:8], (16, 64)).dense())
    # and the neighbours' class coverages are read in the same band: a band is compared with bands
    ids = [n.id for n in a2.neighbours]
    band = np.stack(
        [fu.coverage(fu.argmax_labels(np.asarray(x[:, 4:8], np.float32)), 4) for x in idx.stored_logits(ids)]
    )
    ck, cl = eng.neighbour_coverages(a2)
    np.testing.assert_allclose(ck, band[:2].mean(0))
    np.testing.assert_allclose(cl, band.mean(0))
    assert not np.allclose(cl, idx.coverage[ids].mean(0))  # the whole frames' proportions differ
    stretch = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), alpha=0.1, reference_fit="stretch")
    a3 = stretch.analyse(wide, k=2, l=4, place="placeA")
    np.testing.assert_array_equal(stretch.template(a3).dense(), fu.ResizedLogits(mean, (16, 64)).dense())
    np.testing.assert_allclose(stretch.neighbour_coverages(a3)[1], idx.coverage[ids].mean(0))
    with pytest.raises(EngineError, match="reference fit must be one of crop, stretch"):
        Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), reference_fit="squash")  # type: ignore[arg-type]


def test_a_query_of_another_geometry_is_retrieved_through_its_window_where_asked(
    syn_refs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    idx = ReferenceIndex(_syn_build(syn_refs, tmp_path / "idx"))
    frame_eng = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor())
    window_eng = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), retrieval_fit="window")
    assert frame_eng.retrieval_fit == "frame"  # the default
    scene = imaging.decode(sorted(syn_refs.iterdir())[0])  # reference 0, of placeA
    # the references' own geometry: the window is the whole grid, so retrieval is today's, value for value
    a_f, a_w = frame_eng.analyse(scene, 2, 4, place="placeA"), window_eng.analyse(scene, 2, 4, place="placeA")
    np.testing.assert_array_equal(a_w.descriptor, a_f.descriptor)
    assert a_w.neighbours == a_f.neighbours and a_w.retrieval == "frame"
    # a 4:1 band of it (stored grid 12 x 16: rows 4..7): compared on the thumbnail's patch rows 2 and 3 alone
    wide = np.ascontiguousarray(scene[16:32])
    a = window_eng.analyse(wide, 2, 4)
    assert a.retrieval == "window" and window_eng.reference_domain(a).to_dict()["retrieval"] == "window"
    # the band finds the frame it was cut from, at a cosine of 1 on the cells it holds
    assert a.neighbours[0].id == 0 and a.neighbours[0].similarity == pytest.approx(1.0, abs=1e-5)
    part = ThumbnailDescriptor().describe_window(wide, (1 / 3, 2 / 3, 0.0, 1.0))
    assert part is not None
    mask = part[1]
    sub = np.asarray(idx.descriptors)[:, mask]
    cos = sub @ part[0][mask] / np.linalg.norm(sub, axis=1)
    assert [n.id for n in a.neighbours] == list(np.argsort(-cos, kind="stable")[:4])
    np.testing.assert_allclose([n.similarity for n in a.neighbours], np.sort(cos)[::-1][:4], atol=1e-5)
    squeezed = frame_eng.analyse(wide, 2, 4)
    assert squeezed.retrieval == "frame" and squeezed.neighbours[0].similarity < 0.5  # the whole-frame layout
    # the exclusions hold as in any search
    assert all(n.place != "placeA" for n in window_eng.analyse(wide, 2, 4, place="placeA").neighbours)
    # a stretched reference is laid whole: no window to retrieve through
    stretch = Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), reference_fit="stretch", retrieval_fit="window")
    assert stretch.analyse(wide, 2, 4).retrieval == "frame"
    with pytest.raises(EngineError, match="retrieval fit must be one of frame, window"):
        Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), retrieval_fit="band")  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="dims must be a boolean mask"):
        idx.search(part[0], 4, dims=mask[:-1])
    with pytest.raises(StoreError, match="dims must be a boolean mask"):
        idx.search(part[0], 4, dims=np.zeros_like(mask))
    # exact, so bounded: an index beyond the windowed search's size is refused at start-up, and by the store
    monkeypatch.setattr(store_reader, "WINDOW_SEARCH_MAX", len(idx) - 1)
    with pytest.raises(EngineError, match=f"for at most {len(idx) - 1} references; the index holds {len(idx)}"):
        Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), retrieval_fit="window")
    with pytest.raises(StoreError, match="retrieve by the whole frame"):
        idx.search(part[0], 4, dims=mask)
    assert len(idx.search(part[0], 4)) == 4  # the whole frame's search is not bounded by it
    monkeypatch.setattr(store_reader, "WINDOW_SEARCH_MAX", len(idx))  # at the bound it serves
    assert Engine(idx, synthetic_segmenter(), ThumbnailDescriptor(), retrieval_fit="window").retrieval_fit == "window"
    assert len(idx.search(part[0], 4, dims=mask)) == 4


def test_encoder_grid_retrieval_through_the_window_pools_the_querys_own_forward(syn_refs: Path, tmp_path: Path) -> None:
    seg = synthetic_segmenter()
    desc = EncoderGridDescriptor(seg, feature_channels(seg))
    idx = ReferenceIndex(build_index(syn_refs, tmp_path / "idx", "synthetic", seg=seg, desc=desc, progress=False))
    eng = Engine(idx, seg, desc, retrieval_fit="window")
    wide = np.ascontiguousarray(imaging.decode(sorted(syn_refs.iterdir())[0])[16:32])  # reference 0's 4:1 band
    forwards = []
    run = seg.run
    seg.run = lambda images: forwards.append(len(images)) or run(images)  # type: ignore[method-assign]
    a = eng.analyse(wide, 2, 4)
    assert forwards == [1] and a.retrieval == "window"  # one forward: its features are the descriptor's too
    assert a.neighbours[0].id == 0  # the band's pooled features match its frame's middle row of cells best


def test_a_network_file_takes_its_working_scale_from_its_sidecar(tmp_path: Path) -> None:
    net = synthetic_torchscript(tmp_path / "net")
    with pytest.raises(ModelError, match=r"set short_side in .*colournet\.pt.s sidecar"):
        get_segmenter(str(net), short_side=352)


@needs_assets
def test_queries_run_at_the_working_scale_the_index_was_built_at(real_index: Path, weights_dir: Path,
                                                                 tmp_path: Path) -> None:  # fmt: skip
    m = json.loads((resolve_index(real_index) / "manifest.json").read_text())
    assert m["build_settings"]["input_short_side"] is None and m["reference_size"] == [360, 480]
    assert Engine.from_index(real_index, weights_dir).segmenter.preprocessing.short_side == 352  # the network's
    copy = tmp_path / "index"
    shutil.copytree(resolve_index(real_index), copy)
    m["build_settings"]["input_short_side"] = 384  # as `index build --input-short-side 384` records it
    (copy / "manifest.json").write_text(json.dumps(m))
    eng = Engine.from_index(copy, weights_dir, verify=False)
    assert eng.segmenter.preprocessing.input_size(375, 1242) == (384, 1280)


def test_the_engine_runs_the_network_once_per_query_and_its_passes_where_asked(
    syn_refs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The encoder-grid descriptor is read from the forward the labels come from: one forward per query, not
    # two. priors="torch" keeps the logits on the network's device (a DeviceLogits) and gives the NumPy
    # engine's answer; an unknown backend is refused at start-up, naming the two there are. The query is
    # not a reference: queried as itself, a reference's confidence ties its own, which the device's mean
    # (equal to float32 rounding) may put on either side (app/models/device_logits.py).
    from app.models.device_logits import DeviceLogits

    seg = synthetic_segmenter()
    desc = get_descriptor("encoder-grid", seg)
    out = build_index(syn_refs, tmp_path / "idx", "synthetic", seg=seg, desc=desc, progress=False)  # type: ignore[arg-type]
    idx = ReferenceIndex(out)
    calls: list[int] = []
    forward = seg.forward_fn

    def counted(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        calls.append(x.shape[0])
        return forward(x)

    monkeypatch.setattr(seg, "forward_fn", counted)
    host, dev = Engine(idx, seg, desc, alpha=0.1), Engine(idx, seg, desc, alpha=0.1, priors="torch")
    img = imaging.decode(sorted(syn_refs.iterdir())[0])
    img = img ^ np.random.default_rng(1).integers(0, 4, img.shape, np.uint8)  # a look-alike of placeA_0000
    for eng, kind in ((host, np.ndarray), (dev, DeviceLogits)):
        calls.clear()
        a = eng.analyse(img, k=2, l=4, place="placeA")
        assert calls == [1] and isinstance(a.logits, kind)
    a, b = host.analyse(img, k=2, l=4, place="placeA"), dev.analyse(img, k=2, l=4, place="placeA")
    ra, rb = host.apply(a, DEFAULT), dev.apply(b, DEFAULT)
    np.testing.assert_array_equal(rb.labels, ra.labels)
    assert rb.extra == ra.extra
    with pytest.raises(EngineError, match=r"^priors backend must be numpy or torch, got 'jax'$"):
        Engine(idx, seg, desc, priors="jax")  # type: ignore[arg-type]
    # an index whose manifest records no segmenter (made by hand) opens: there are no weights to compare
    del idx.manifest["segmenter"]
    assert Engine(idx, seg, desc).segmenter is seg

"""Every method's answer from its own parts: which prior, which coverages, which fusion, and what it returns.

The oracles are built here from the index's stored arrays and torch's own resize, not from the engine: a
method wired to another prior, to the network's coverages instead of the ground truth's, or returning
another class's mask gives other numbers. Synthetic index (always runs).
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.nn import functional as F

from app import imaging
from app.core import fusion as fu
from app.core import geometry
from app.core.methods import DEFAULT, PRODUCT
from app.engine import Engine, EngineError
from app.models.descriptors import ThumbnailDescriptor
from app.store.reader import ReferenceIndex
from index_builder.build import build_index
from tests.helpers import synthetic_scene, synthetic_segmenter, write_scenes

K, L = 3, 9
SIZE = (60, 80)


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Engine:
    root = tmp_path_factory.mktemp("methods")
    refs = write_scenes(root / "refs", 8, "placeA", 0)
    write_scenes(refs, 8, "placeB", 300)
    write_scenes(refs, 8, "placeC", 600)
    seg = synthetic_segmenter()
    labels = root / "labels"
    labels.mkdir()
    for i, f in enumerate(sorted(refs.iterdir())):
        # ground truth that is not the network's argmax: the lower rows are class 0 (in every other frame
        # more of them), so the ground truth's coverages and pseudo-logits differ from the network's
        lab = seg.logits(imaging.decode(f)).argmax(0).astype(np.uint8)
        lab[-(20 if i % 2 else 10) :] = 0
        Image.fromarray(lab).save(labels / f.name)
    out = build_index(refs, root / "idx", "synthetic", seg=seg, desc=ThumbnailDescriptor(), progress=False,
                      labels=labels, gt_priors=True)  # fmt: skip
    return Engine(ReferenceIndex(out), seg, ThumbnailDescriptor())


def _resized_mean(rows: np.ndarray) -> torch.Tensor:
    mean = torch.from_numpy(np.asarray(rows, dtype=np.float32)).mean(0, keepdim=True)
    return F.interpolate(mean, size=SIZE, mode="bilinear", align_corners=False)[0]


def _coverages(rows: np.ndarray, n: int) -> np.ndarray:
    return np.stack([np.bincount(np.asarray(r, np.float32).argmax(0).ravel(), minlength=n) / r[0].size for r in rows])


def test_each_method_answers_from_its_own_prior_and_coverages(engine: Engine) -> None:
    idx = engine.index
    img = synthetic_scene(4242, *SIZE)
    a = engine.analyse(img, K, L, place="placeA")
    ids = [n.id for n in a.neighbours]
    road = engine.road
    n = engine.n_classes
    q = engine.segmenter.logits(img)
    assert idx.gt_logits is not None and idx.mean_logits is not None
    want = {
        "base": q.argmax(0),
        "dataset-avg": F.interpolate(
            torch.from_numpy(np.asarray(idx.mean_logits, np.float32))[None],
            size=SIZE,
            mode="bilinear",
            align_corners=False,
        )[0]
        .argmax(0)
        .numpy(),
        "prior": _resized_mean(idx.logits[sorted(ids[:K])]).argmax(0).numpy(),
        "gt-prior": _resized_mean(idx.gt_logits[sorted(ids[:K])]).argmax(0).numpy(),
    }
    cov = {False: idx.coverage[ids].astype(np.float64), True: _coverages(idx.gt_logits[ids], n)}
    # the choices a wiring slip would make give other answers here, so the checks below can fail
    assert (want["gt-prior"] != want["prior"]).mean() > 0.01 and (want["prior"] != want["base"]).mean() > 0.01
    assert (want["dataset-avg"] != want["base"]).mean() > 0.01
    assert np.abs(cov[True][:K].mean(0) - cov[False][:K].mean(0)).max() > 1e-3
    for name in (m.name for m in PRODUCT):
        r = engine.apply(a, name)
        assert r.method == name
        assert r.labels.shape == SIZE and r.road_mask.dtype == bool
        np.testing.assert_array_equal(r.road_mask, r.labels == road, err_msg=name)
        if name in want:
            assert (r.labels == want[name]).mean() >= 0.999, name  # float ties aside
        m = engine.method(name)
        if m.prior in ("none", "dataset"):
            assert r.coverage_k is None and r.template_road_mask() is None
            continue
        gt = m.uses_gt
        assert r.coverage_k is not None and r.coverage_l is not None, name
        np.testing.assert_allclose(r.coverage_k, cov[gt][:K].mean(0), atol=1e-7, err_msg=name)
        np.testing.assert_allclose(r.coverage_l, cov[gt].mean(0), atol=1e-7, err_msg=name)
        template = (want["gt-prior"] if gt else want["prior"]) == road
        t_road = r.template_road_mask()
        assert t_road is not None and (t_road == template).mean() >= 0.999, name


def test_the_papers_update_is_fed_the_template_and_coverages_of_its_neighbours(engine: Engine) -> None:
    idx = engine.index
    img = synthetic_scene(77, *SIZE)
    a = engine.analyse(img, K, L, place="placeB")
    ids = [n.id for n in a.neighbours]
    q = engine.segmenter.logits(img)
    small = np.asarray(idx.logits[sorted(ids[:K])], np.float32).mean(0)
    cov = idx.coverage[ids].astype(np.float64)
    for name, variant in (("paper", "bayes"), ("paper-literal", "paper-literal")):
        r = engine.apply(a, name)
        want = fu.similar_place_fusion(q, fu.ResizedLogits(small, SIZE), cov[:K].mean(0), cov.mean(0), engine.targets,
                                       sigma_fallback=idx.sigma_ref, variant=variant)  # fmt: skip
        assert (r.labels == want.labels).mean() >= 0.999, name
        assert r.omega is not None and r.gain is not None
        np.testing.assert_allclose(r.omega, want.omega, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(r.gain, want.gain, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(r.coverage_query, fu.coverage(q.argmax(0), engine.n_classes), atol=1e-9)
    lit, cor = engine.apply(a, "paper-literal"), engine.apply(a, "paper")
    assert (lit.labels != cor.labels).mean() > 0.01  # the two forms are told apart here


def test_a_ground_truth_method_on_an_index_without_them_is_refused(engine: Engine, tmp_path: Path) -> None:
    refs = write_scenes(tmp_path / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    seg = synthetic_segmenter()
    plain = Engine(ReferenceIndex(build_index(refs, tmp_path / "idx", "synthetic", seg=seg, desc=ThumbnailDescriptor(),
                                              progress=False)), seg, ThumbnailDescriptor())  # fmt: skip
    a = plain.analyse(synthetic_scene(5, *SIZE), 2, 4, place="placeA")
    for name in ("gt-prior", "gt-prior+query"):
        with pytest.raises(
            EngineError, match=re.escape(f"method {name} needs an index built with --labels and --gt-priors")
        ):
            plain.apply(a, name)


def test_an_index_and_a_network_that_do_not_belong_together_are_refused_with_what_differs(engine: Engine) -> None:
    idx, seg = engine.index, engine.segmenter
    other = replace(seg, class_names=(*seg.class_names[:-1], "lamp"))
    said = f"segmenter {seg.name} has classes {other.class_names}, the index has {idx.class_names}: use the segmenter"
    with pytest.raises(EngineError, match=re.escape(said)):
        Engine(idx, other, ThumbnailDescriptor())
    want = idx.manifest["segmenter"]["weights_sha256"]
    with pytest.raises(EngineError, match=f"segmenter weights 0123456789ab differ from the index's {want[:12]}: "):
        Engine(idx, replace(seg, weights_sha256="0123456789abcdef"), ThumbnailDescriptor())
    small = ThumbnailDescriptor(size=(16, 16), patch=4)
    dim = idx.manifest["counts"]["descriptor_dim"]
    with pytest.raises(EngineError, match=f"descriptor thumbnail has {small.dim} dims, the index {dim}"):
        Engine(idx, seg, small)


def test_k_and_l_are_bounded_by_the_index_and_the_stages_are_timed_in_milliseconds(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    img = synthetic_scene(9, *SIZE)
    n = len(engine.index)
    assert len(engine.analyse(img, 1, 2).neighbours) == 2  # the smallest k and l
    assert len(engine.analyse(img, 1, n).neighbours) == n  # every reference
    with pytest.raises(EngineError, match=f"l={n + 1} exceeds the {n} references in the index"):
        engine.analyse(img, 1, n + 1)
    for k, l in ((0, 4), (4, 4), (5, 4)):
        with pytest.raises(EngineError, match=f"need 1 <= k < l, got k={k}, l={l}"):
            engine.analyse(img, k, l)
    # each stage made to take at least 30 ms: its timing is that many milliseconds, and no more than the call
    import time as _time

    def slow(f):  # type: ignore[no-untyped-def]
        def run(*a, **kw):  # type: ignore[no-untyped-def]
            _time.sleep(0.03)
            return f(*a, **kw)

        return run

    monkeypatch.setattr(engine.segmenter, "forward_fn", slow(engine.segmenter.forward_fn))
    monkeypatch.setattr(engine.descriptor, "describe_batch", slow(engine.descriptor.describe_batch))
    monkeypatch.setattr(engine.index, "search", slow(engine.index.search))
    t0 = _time.perf_counter()
    a = engine.analyse(img, K, L)
    wall = (_time.perf_counter() - t0) * 1e3
    for stage in ("forward", "descriptor", "search"):
        assert 30 <= a.timings_ms[stage] <= wall, (stage, a.timings_ms)
    assert sum(a.timings_ms[s] for s in ("forward", "descriptor", "search")) <= wall


def test_the_engine_readies_the_network_for_the_references_frame_size(engine: Engine) -> None:
    asked: list[tuple[int, int]] = []
    seg = replace(engine.segmenter, prepare_fn=lambda shape: asked.append(shape) or True)
    eng = Engine(engine.index, seg, ThumbnailDescriptor())
    assert eng.expected_sizes() == [(48, 64)]  # the references' frames (write_scenes' size)
    eng.prepare()
    assert asked == [seg.preprocessing.input_size(48, 64)]  # the network's input for that frame


def test_a_reference_as_a_query_gets_its_neighbours_coverages_and_omega(engine: Engine) -> None:
    """What /neighbours shows for an indexed reference, against an oracle from the stored coverages."""
    idx = engine.index
    rid = 3
    r = engine.reference_neighbours(rid, K, L)
    ids = [n.id for n in r.neighbours]
    assert len(ids) == L and all(n.place != idx.references[rid].place for n in r.neighbours)
    cov = idx.coverage.astype(np.float64)
    np.testing.assert_allclose(r.coverage_query, cov[rid], atol=1e-12)
    np.testing.assert_allclose(r.coverage_k, cov[ids[:K]].mean(0), atol=1e-6)
    np.testing.assert_allclose(r.coverage_l, cov[ids].mean(0), atol=1e-6)
    h, w = idx.manifest["store_resolution"]
    ones = np.ones(engine.n_classes)
    want, _ = fu.omega_and_gain(cov[rid], cov[ids[:K]].mean(0), cov[ids].mean(0), ones, ones, h * w)
    np.testing.assert_allclose(r.omega, want, rtol=1e-5)  # the stored coverages are float32
    slip, _ = fu.omega_and_gain(cov[rid], cov[ids].mean(0), cov[ids].mean(0), ones, ones, h * w)  # C_l for C_k
    assert np.abs(r.omega - slip).max() > 1e-3
    assert len(engine.reference_neighbours(rid, 1, 2).neighbours) == 2  # the smallest k and l
    n = len(idx)
    with pytest.raises(EngineError, match=f"no reference {n}; ids run 0..{n - 1}"):
        engine.reference_neighbours(n, K, L)
    assert engine.reference_neighbours(n - 1, K, L).coverage_query.shape == (engine.n_classes,)
    for k, l in ((0, 4), (4, 4)):
        with pytest.raises(EngineError, match=f"need 1 <= k < l, got k={k}, l={l}"):
            engine.reference_neighbours(rid, k, l)


@pytest.mark.parametrize(
    ("bad", "said"),
    [
        ("query", "query_logits must be a (C, H, W) logit array"),
        ("template", "template_logits must be a (C, H, W) logit array"),
        ("shape", "query_logits"),
        ("coverage_k", "coverage_k holds fractions of pixels"),
        ("coverage_l", "coverage_l holds fractions of pixels"),
        ("sigma", "sigma_fallback must have shape (4,)"),
    ],
)
def test_the_fusion_names_the_input_that_is_wrong(bad: str, said: str) -> None:
    rng = np.random.default_rng(0)
    q = rng.standard_normal((4, 6, 8)).astype(np.float32)
    s = rng.standard_normal((4, 6, 8)).astype(np.float32)
    ck = cl = np.full(4, 0.25)
    sigma: np.ndarray | None = np.ones(4)
    if bad == "query":
        q = q[0]
    elif bad == "template":
        s = s[0]
    elif bad == "shape":
        s = s[:, :5]
    elif bad == "coverage_k":
        ck = np.full(4, 2.0)
    elif bad == "coverage_l":
        cl = np.full(4, -1.0)
    else:
        sigma = np.ones(3)
    with pytest.raises(Exception, match=re.escape(said)) as e:
        fu.similar_place_fusion(q, s, ck, cl, 0, sigma_fallback=sigma)
    if bad == "shape":
        assert "template_logits" in str(e.value)


def test_a_normal_query_left_as_it_is_gets_the_full_account_of_why(engine: Engine) -> None:
    """The coverage trigger's quick answer: the network's labels, and every statistic the fused answer has."""
    method = replace(DEFAULT, name="coverage-trigger-here", trigger="coverage")
    idx = engine.index
    scenes = [synthetic_scene(i, 48, 64) for i in range(6)]
    for img in scenes:
        a = engine.analyse(img, K, L)
        r = engine.apply(a, method)
        if r.extra.get("prior_weight") == 0.0:
            break
    else:
        pytest.fail("no synthetic scene passed the coverage test")
    ids = [n.id for n in a.neighbours]
    q = engine.segmenter.logits(img)
    lab = q.argmax(0)
    n = engine.n_classes
    cov_q = np.bincount(lab.ravel(), minlength=n) / lab.size
    cov = idx.coverage.astype(np.float64)
    ones = np.ones(n)
    want_omega, _ = fu.omega_and_gain(cov_q, cov[ids[:K]].mean(0), cov[ids].mean(0), ones, ones, lab.size)
    assert r.method == "coverage-trigger-here" and "template" not in a.timings_ms and a.timings_ms["fusion"] > 0
    np.testing.assert_array_equal(r.labels, lab)
    np.testing.assert_array_equal(r.road_mask, lab == engine.road)
    assert r.omega is not None and r.gain is not None and r.coverage_query is not None
    np.testing.assert_allclose(r.omega, want_omega, rtol=1e-5)
    np.testing.assert_array_equal(r.gain, np.zeros(n))
    np.testing.assert_allclose(r.coverage_query, cov_q, atol=1e-12)
    np.testing.assert_allclose(r.coverage_k, cov[ids[:K]].mean(0), atol=1e-6)
    np.testing.assert_allclose(r.coverage_l, cov[ids].mean(0), atol=1e-6)
    p, beta = engine.coverage_test(a)
    assert r.extra["p_value"] == p and r.extra["prior_weight"] == beta == 0.0
    assert "confidence_p_value" in r.extra and 0 < r.extra["confidence_p_value"] <= 1
    weights = r.prior_weight_map()
    assert weights is not None and weights.shape == lab.shape and weights.dtype == np.float32 and not weights.any()
    road = r.template_road_mask()  # the coarse template's road, formed on demand
    prior = engine.apply(a, "prior").template_road_mask()
    assert road is not None and prior is not None and (road == prior).mean() > 0.9
    # exactly: the top-k's mean stored map, its argmax enlarged by nearest stored pixel (row i of H reads
    # stored row floor(i h / H), the last rows the last stored row)
    small = np.asarray(idx.stored_logits(ids[:K], float32=True), np.float32).mean(0).argmax(0)
    h, w = lab.shape
    rows, cols = np.arange(h) * small.shape[0] // h, np.arange(w) * small.shape[1] // w
    assert rows[-1] == small.shape[0] - 1 and cols[-1] == small.shape[1] - 1
    np.testing.assert_array_equal(road, small[rows][:, cols] == engine.road)
    assert road[-1].any() or not (small[-1] == engine.road).any()  # the last stored row is read


def test_a_template_handed_in_replaces_its_own_kind_only(engine: Engine) -> None:
    # research code hands a query another template (research/probes/template_alignment.py): the labels
    # cached from the old one must go, and the ground truth's template must stay as it was
    a = engine.analyse(synthetic_scene(77, *SIZE), K, L, place="placeA")
    n, road, other = engine.n_classes, engine.road, (engine.road + 1) % engine.n_classes
    np.testing.assert_array_equal(engine.template_labels(a), engine.template(a, gt=False).labels())
    gt_before = engine.template_labels(a, gt=True).copy()
    assert not np.array_equal(gt_before, engine.template_labels(a))  # two templates, told apart
    flat = np.zeros((n, 3, 4), np.float32)
    flat[road] = 5.0
    a.use_template(fu.ResizedLogits(flat, a.image_size))
    assert (engine.template_labels(a) == road).all()
    np.testing.assert_array_equal(engine.template_labels(a, gt=True), gt_before)
    flat_other = np.zeros_like(flat)
    flat_other[other] = 5.0
    a.use_template(fu.ResizedLogits(flat_other, a.image_size), gt=True)
    assert (engine.template_labels(a, gt=True) == other).all() and (engine.template_labels(a) == road).all()
    # the methods read the template handed in: the prior alone is all road now
    assert engine.apply(a, "prior").road_mask.all()


def test_stage_timings_are_the_clocks_milliseconds_and_add_up(engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
    # the engine's clock made to advance exactly 0.25 s per reading: every stage is 250 ms to the bit, and a
    # stage timed twice (the calibrated methods' tests, then the fusion) adds its parts
    import types

    import app.engine as engine_module

    ticks = iter(range(10_000))
    monkeypatch.setattr(engine_module, "time", types.SimpleNamespace(perf_counter=lambda: 0.25 * next(ticks)))
    a = engine.analyse(synthetic_scene(9, *SIZE), K, L)
    assert a.timings_ms == {"forward": 250.0, "descriptor": 250.0, "search": 250.0}
    a.spent("fusion", engine_module.time.perf_counter())  # one tick later: 250 ms
    a.spent("fusion", engine_module.time.perf_counter() - 1.0)  # 1 s before, read one tick later: 1250 ms
    assert a.timings_ms["fusion"] == 250.0 + 1250.0
    np.testing.assert_array_equal(a.descriptor, engine.descriptor.describe_batch([synthetic_scene(9, *SIZE)])[0])


def test_a_query_excludes_references_near_its_gps_and_the_ids_it_names(tmp_path: Path) -> None:
    # 3 places of 4 frames; place A's frames lie 40-70 m from the query's position, the others kilometres
    # away: a 100 m radius excludes all of A, a radius of 0 none (so a dropped radius shows), and named ids go
    refs = write_scenes(tmp_path / "refs", 4, "placeA", 0)
    write_scenes(refs, 4, "placeB", 300)
    write_scenes(refs, 4, "placeC", 600)
    lat0, lon0 = 51.5, -0.12
    rows = ["image,place,lat,lon"]
    for f in sorted(refs.iterdir()):
        place, i = f.stem.split("_")
        north = {"placeA": 0.00036 + 0.0001 * int(i), "placeB": 0.05, "placeC": -0.05}[place]  # 40-73 m, 5.5 km
        rows.append(f"{f.name},{place},{lat0 + north},{lon0}")
    (tmp_path / "meta.csv").write_text("\n".join(rows) + "\n")
    seg = synthetic_segmenter()
    out = build_index(refs, tmp_path / "idx", "synthetic", seg=seg, desc=ThumbnailDescriptor(), progress=False,
                      meta=tmp_path / "meta.csv")  # fmt: skip
    engine = Engine(ReferenceIndex(out), seg, ThumbnailDescriptor(), exclusion_radius_m=100.0)
    img = synthetic_scene(2, 48, 64)  # place A's own scene: its frames are its nearest neighbours
    places = engine.index.places
    assert places[engine.analyse(img, 1, 4).neighbours[0].id] == "placeA"
    near = engine.analyse(img, 1, 8, gps=(lat0, lon0))
    assert not any(places[n.id] == "placeA" for n in near.neighbours)
    a, _ = engine.query(img, "base", 1, 8, gps=(lat0, lon0))
    assert [n.id for n in a.neighbours] == [n.id for n in near.neighbours]
    engine.exclusion_radius_m = 0.0
    assert any(places[n.id] == "placeA" for n in engine.analyse(img, 1, 8, gps=(lat0, lon0)).neighbours)
    first = engine.analyse(img, 1, 4).neighbours[0].id
    assert first not in [n.id for n in engine.analyse(img, 1, 4, exclude_ids=[first]).neighbours]
    with pytest.raises(EngineError, match="only 8 references remain after excluding the query's place; need l=9"):
        engine.analyse(img, 1, 9, place="placeA")


def test_the_coarse_template_road_of_portrait_references_reads_every_stored_row(tmp_path: Path) -> None:
    # references taller than wide: the enlargement's row and column clamps are each the right axis's
    refs = write_scenes(tmp_path / "refs", 4, "placeA", 0, h=64, w=48)
    write_scenes(refs, 4, "placeB", 300, h=64, w=48)
    seg = synthetic_segmenter()
    out = build_index(refs, tmp_path / "idx", "synthetic", seg=seg, desc=ThumbnailDescriptor(), progress=False)
    engine = Engine(ReferenceIndex(out), seg, ThumbnailDescriptor())
    a = engine.analyse(synthetic_scene(5, 64, 48), 2, 4)
    small = np.asarray(engine.index.stored_logits([n.id for n in a.top_k], float32=True), np.float32)
    lab = small.mean(0).argmax(0)
    assert lab.shape[0] > lab.shape[1]
    rows, cols = np.arange(64) * lab.shape[0] // 64, np.arange(48) * lab.shape[1] // 48
    # the picture's template road of a query left as it is (what /segment's overlay draws)
    got = engine._coarse_template_road(a, False)
    np.testing.assert_array_equal(got, lab[rows][:, cols] == engine.road)


def _dusk(seed: int) -> np.ndarray:
    """A synthetic scene at half its brightness: the network's coverage fails and the calibrated methods fuse."""
    return (synthetic_scene(seed, *SIZE).astype(np.float32) * 0.5).astype(np.uint8)


def test_each_calibrated_variant_fuses_with_its_own_pooling_rule_template_and_coverages(engine: Engine) -> None:
    from app.core.calibrated import calibrated_fusion
    from app.core.methods import get as method

    idx, n = engine.index, engine.n_classes
    variants = [DEFAULT, replace(DEFAULT, name="product-here", pooling="product"),
                replace(DEFAULT, name="evidence-here", rule="evidence"), method("gt-prior+query")]  # fmt: skip
    checked_maps = 0
    # at dusk; and a clean frame that only the ground truth's coverage test flags
    for when, img in (("dusk", _dusk(4005)), ("clean", synthetic_scene(4003, *SIZE))):
        a = engine.analyse(img, K, L, place="placeA")
        ids = [x.id for x in a.neighbours]
        q = engine.segmenter.logits(img)
        cov = {False: idx.coverage[ids].astype(np.float64), True: _coverages(idx.gt_logits[ids], n)}
        got = {}
        for m in variants:
            gt = m.uses_gt
            stored = idx.gt_logits if gt else idx.logits
            template = fu.ResizedLogits(np.asarray(stored[sorted(ids[:K])], np.float32).mean(0), SIZE)
            want = calibrated_fusion(
                q, template, cov[gt][:K].mean(0), cov[gt].mean(0), engine.targets, idx.calibration, engine.alpha,
                pooling=m.pooling, rule=m.rule, reference_confidences=idx.confidence,
                query_confidence=engine.query_confidence(a), reference_corrections=idx.corrections,
            )  # fmt: skip
            r = got[m.name] = engine.apply(a, m)
            assert (r.labels == want.labels).mean() >= 0.999, m.name
            assert r.extra["prior_weight"] == pytest.approx(want.prior_weight), m.name
            weights = r.prior_weight_map()  # the picture's weight map: the prior's weight on the union
            assert weights is not None and weights.dtype == np.float32, m.name
            if r.extra["prior_weight"] > 0 and want.pixel_weights is None:
                np.testing.assert_array_equal(weights, np.where(want.union, np.float32(want.prior_weight), 0))
                checked_maps += 1
        base = engine.apply(a, "base").labels
        if when == "clean":
            assert got["prior+query"].extra["prior_weight"] == 0.0 and np.array_equal(got["prior+query"].labels, base)
            assert got["gt-prior+query"].extra["prior_weight"] > 0 and (got["gt-prior+query"].labels != base).any()
        else:  # each variant gives its own answer here, so a slip that picks another's shows
            for other in ("product-here", "evidence-here", "gt-prior+query"):
                assert (got[other].labels != got["prior+query"].labels).mean() > 0.001, other
            # the coverage trigger's tests run before the template is built; their time is part of the
            # fusion's, and no other stage appears
            b = engine.analyse(img, K, L, place="placeA")
            assert engine.apply(b, replace(DEFAULT, name="coverage-here", trigger="coverage")).extra["prior_weight"] > 0
            assert set(b.timings_ms) == {"forward", "descriptor", "search", "template", "fusion"}
    assert checked_maps >= 3


def test_a_template_can_be_handed_to_a_fresh_analysis(engine: Engine) -> None:
    a = engine.analyse(synthetic_scene(78, *SIZE), K, L)
    flat = np.zeros((engine.n_classes, 3, 4), np.float32)
    flat[engine.road] = 5.0
    a.use_template(fu.ResizedLogits(flat, a.image_size))  # no labels were cached yet: nothing to drop
    assert (engine.template_labels(a) == engine.road).all()


def test_a_references_neighbours_say_how_many_other_places_offer(engine: Engine) -> None:
    n = len(engine.index)  # 24 references in 3 places of 8: a reference has 16 from other places
    assert len(engine.reference_neighbours(0, 2, 16).neighbours) == 16
    with pytest.raises(EngineError, match=r"^only 16 references remain after excluding the query's place; need l=17"):
        engine.reference_neighbours(0, 2, 17)
    with pytest.raises(EngineError, match=f"no reference {n}; ids run 0..{n - 1}"):
        engine.reference_neighbours(n, 2, 4)


def test_a_ground_truth_method_on_the_coverage_trigger_tests_and_pictures_with_the_ground_truth(engine: Engine) -> None:
    # the coverage trigger answers a normal query without the template; a ground-truth variant must run its
    # tests on the ground truth's coverages and draw the ground truth's template road
    from app.core.methods import get as method

    gt_cov = replace(method("gt-prior+query"), name="gt-coverage-here", trigger="coverage")
    net_cov = replace(DEFAULT, name="coverage-here", trigger="coverage")
    idx, n = engine.index, engine.n_classes
    clean = synthetic_scene(4003, *SIZE)  # normal for the network's coverages, not for the ground truth's
    a = engine.analyse(clean, K, L, place="placeA")
    assert engine.apply(a, net_cov).extra["prior_weight"] == 0.0
    assert engine.apply(a, gt_cov).extra["prior_weight"] > 0
    for seed in range(20):  # a frame both leave as it is: the picture's template road is the ground truth's
        b = engine.analyse(synthetic_scene(seed, *SIZE), K, L, place="placeA")
        r = engine.apply(b, gt_cov)
        if r.extra["prior_weight"] == 0.0 and "confidence_p_value" in r.extra:
            break
    else:
        pytest.fail("no synthetic scene passed the ground truth's coverage test")
    ids = [x.id for x in b.neighbours]
    small = np.asarray(idx.gt_logits[sorted(ids[:K])], np.float32).mean(0).argmax(0)
    rows, cols = np.arange(SIZE[0]) * small.shape[0] // SIZE[0], np.arange(SIZE[1]) * small.shape[1] // SIZE[1]
    np.testing.assert_array_equal(r.template_road_mask(), small[rows][:, cols] == engine.road)
    # a wide frame sees the references through a window: its coverages are the ground truth's in that window
    wide = np.ascontiguousarray(synthetic_scene(7, 90, 80)[25:55])  # 30 x 80, aspect 8:3
    w = engine.analyse(wide, K, L, place="placeA")
    got = engine.apply(w, gt_cov)
    window = geometry.aspect_window(idx.gt_logits.shape[2:], idx.reference_aspect, wide.shape[:2])
    ids = [x.id for x in w.neighbours]
    cov = geometry.window_coverages(np.asarray(idx.gt_logits[ids], np.float32), window, n)
    assert window != (slice(0, idx.gt_logits.shape[2]), slice(0, idx.gt_logits.shape[3]))
    np.testing.assert_allclose(got.coverage_k, cov[:K].mean(0), atol=1e-9)
    np.testing.assert_allclose(got.coverage_l, cov.mean(0), atol=1e-9)
    assert np.abs(got.coverage_l - engine.apply(w, net_cov).coverage_l).max() > 1e-3  # told apart


def test_the_picture_test_reads_the_frames_structure_against_the_references_thumbnails(engine: Engine) -> None:
    """Rule ``look`` (NOTES.md section 19): the query's four MSCN statistics against the same of every reference
    thumbnail, by the conformal Mahalanobis test; a clean scene passes it, a noisy one does not."""
    import research.variants  # noqa: F401  (registers prior+query-look)
    from app.core import photometry

    thumbs = np.asarray(engine.index.thumbnails)
    at = [photometry.STATISTICS.index(s) for s in photometry.STRUCTURE]
    null = photometry.fit_null(np.stack([photometry.frame_statistics(t)[at] for t in thumbs]))
    rng = np.random.default_rng(0)
    clean = synthetic_scene(4006)  # the references' own frame size
    noisy = np.clip(clean + rng.normal(0, 25, clean.shape), 0, 255).astype(np.uint8)
    p = {}
    for name, img in (("clean", clean), ("noisy", noisy)):
        a = engine.analyse(img, K, L, place="placeA")
        p[name] = engine.look_p_value(a)
        small = imaging.thumbnail(img, (int(thumbs.shape[1]), int(thumbs.shape[2])))
        assert p[name] == pytest.approx(null.p_value(photometry.frame_statistics(small)[at]))
        look, default = engine.apply(a, "prior+query-look"), engine.apply(a, "prior+query")
        if p[name] >= engine.alpha:  # the picture passes: the candidate answers as the default
            assert np.array_equal(look.labels, default.labels)
    assert p["clean"] > 0.5 and p["noisy"] == pytest.approx(1 / (len(thumbs) + 1))
    b = engine.analyse(clean, K, L, place="placeA")
    b.image = None
    with pytest.raises(EngineError, match="keeps no image"):
        engine.look_p_value(b)

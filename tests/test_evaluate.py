"""The evaluation: scoring with known answers, deterministic conditions, and a real 5-frame run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.engine import Engine
from app.errors import UserError
from app.evaluation.conditions import CONDITIONS, UNSEEDED, ConditionError, apply_condition
from app.evaluation.evaluate import EvaluationError, Scores, evaluate, scored_truth
from index_builder.build import build_index
from tests.conftest import needs_assets
from tests.helpers import link_frames, scene_and_truth, synthetic_scene, synthetic_torchscript, write_scenes

ROOT = Path(__file__).resolve().parents[1]


def test_scores_pool_road_iou_and_ignore_void() -> None:
    s = Scores(n_classes=3, void=3, road=1)
    truth = np.array([[1, 1, 0, 3]])
    f1 = s.add(np.array([[1, 0, 0, 1]]), truth)  # road: I=1, U=2 (the void pixel is ignored)
    f2 = s.add(np.array([[1, 1, 1, 0]]), truth)  # road: I=2, U=3
    assert f1 == pytest.approx(0.5) and f2 == pytest.approx(2 / 3)
    assert s.road_iou == pytest.approx(100 * 3 / 5)
    assert s.per_frame == [f1, f2]


def test_a_label_value_no_class_maps_to_is_void() -> None:
    table = np.array([1, 3, 5, 7])  # classes 0..3 at odd values; 7 is the void class's
    truth = np.array([[0, 1, 2, 3, 7, 9, 300, -1]])
    assert scored_truth(truth, table, void=7).tolist() == [[7, 1, 7, 3, 7, 7, 7, 7]]
    assert scored_truth(truth, table, void=None).tolist() == [[-1, 1, -1, 3, 7, -1, -1, -1]]
    # without a void class, an unscored pixel is neither road nor a miss
    s = Scores(n_classes=8, void=None, road=1)
    assert s.add(np.array([[1, 1, 1, 0]]), np.array([[1, -1, 0, 1]])) == pytest.approx(1 / 3)


@pytest.mark.parametrize("condition", [c for c in CONDITIONS if c != "none"])
def test_conditions_are_deterministic_for_a_seed(condition: str) -> None:
    img = synthetic_scene(3, 96, 128)
    a = apply_condition(img, condition, 3, seed=1, name="f.png")
    b = apply_condition(img, condition, 3, seed=1, name="f.png")
    c = apply_condition(img, condition, 3, seed=2, name="f.png")
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, img)
    assert np.array_equal(a, c) == (condition in UNSEEDED)  # another seed, other random draws


def test_night_is_dark_and_noisy_and_severity_matters() -> None:
    img = np.full((64, 64, 3), 128, np.uint8)
    mild = apply_condition(img, "night", 1, 0, "x")
    harsh = apply_condition(img, "night", 5, 0, "x")
    assert harsh.mean() < mild.mean() < img.mean()
    assert harsh.std() > 0  # sensor noise
    assert mild[..., 2].mean() > mild[..., 0].mean()  # the cool cast


def test_bad_condition_names() -> None:
    with pytest.raises(ConditionError, match="unknown condition"):
        apply_condition(synthetic_scene(0), "hail")
    with pytest.raises(ConditionError, match=r"severity must be 1\.\.5"):
        apply_condition(synthetic_scene(0), "fog", 9)


def _synthetic_set(tmp_path: Path, seed0: int, **build: object) -> tuple[Engine, Path, Path]:
    """An engine on 12 synthetic references, and 3 queries labelled with the network's own answer."""
    refs = write_scenes(tmp_path / "refs", 6, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    net = synthetic_torchscript(tmp_path / "net")
    eng = Engine.from_index(build_index(refs, tmp_path / "idx", str(net), "thumbnail", progress=False, **build))  # type: ignore[arg-type]
    q, lab = tmp_path / "q", tmp_path / "lab"
    q.mkdir()
    lab.mkdir()
    for i in range(3):
        img = synthetic_scene(seed0 + i)
        Image.fromarray(img).save(q / f"placeQ_{i}.png")
        truth = (eng.segmenter.logits(img).argmax(0)).astype(np.uint8)  # the network is right by construction
        Image.fromarray(truth).save(lab / f"placeQ_{i}.png")
    return eng, q, lab


def test_synthetic_evaluation_known_answers(tmp_path: Path) -> None:
    eng, q, lab = _synthetic_set(tmp_path, 500)
    res = evaluate(
        eng,
        q,
        lab,
        tmp_path / "out",
        ["base", "prior", "paper", "prior+query"],
        k=2,
        l=4,
        label_map="synthetic",
        figures=False,
        progress=False,
    )
    assert res["methods"]["base"]["road_iou"] == 100.0
    assert res["methods"]["base"]["frames_worse_by_5"] == 0.0
    assert all(math.isfinite(v["road_iou"]) for v in res["methods"].values())
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert saved["methods"].keys() == res["methods"].keys() and len(saved["per_frame"]) == 3
    # each frame says why the default did what it did; the set says how often it used the prior
    ev = [fr["evidence"] for fr in saved["per_frame"]]
    assert all(0 < e["p_value"] <= 1 and 0 <= e["prior_weight"] <= 1 for e in ev)
    d = saved["methods"]["prior+query"]
    assert d["frames_fused"] == pytest.approx(np.mean([e["prior_weight"] > 0 for e in ev]), abs=1e-4)
    assert 0 <= d["frames_fused_by_confidence"] <= d["frames_fused"] <= 1
    assert "It used the prior on" in (tmp_path / "out" / "results.md").read_text()


def test_known_answers_from_the_drawn_scenes(tmp_path: Path) -> None:
    # Ground truth as the scenes were drawn, not the network's own answer: by day the colour network is
    # right, at night it calls every pixel void (a collapse), in fog it loses most of the road. 30 day
    # references (more than 1/alpha - 1 = 19, so that a p-value can fall below alpha at all).
    refs = write_scenes(tmp_path / "refs", 15, "placeA", 0)
    write_scenes(refs, 15, "placeB", 100)
    eng = Engine.from_index(
        build_index(refs, tmp_path / "idx", str(synthetic_torchscript(tmp_path / "net")), "thumbnail", progress=False)
    )
    q, lab = tmp_path / "q", tmp_path / "lab"
    q.mkdir()
    lab.mkdir()
    for i in range(6):
        img, truth = scene_and_truth(500 + i)
        Image.fromarray(img).save(q / f"placeQ_{i}.png")
        Image.fromarray(truth).save(lab / f"placeQ_{i}.png")
    iou: dict[str, dict[str, float]] = {}
    fused: dict[str, float] = {}
    for condition in ("none", "night", "fog"):
        res = evaluate(eng, q, lab, tmp_path / condition, ["base", "prior", "paper", "prior+query"], k=2, l=4,
                       label_map="synthetic", condition=condition, figures=False, progress=False)  # fmt: skip
        iou[condition] = {m: v["road_iou"] for m, v in res["methods"].items()}
        fused[condition] = res["methods"]["prior+query"]["frames_fused"]
    # golden figures of this run (road IoU %): the default leaves the working network alone and restores
    # the road where it collapses, as far as the template does
    assert iou["none"]["base"] == 100.0 and iou["none"]["prior+query"] == 100.0 and fused["none"] == 0.0
    assert iou["none"]["prior"] == pytest.approx(85.0, abs=0.5)  # a template is a look-alike, not the scene
    assert iou["night"]["base"] == 0.0 and fused["night"] == 1.0
    assert iou["night"]["prior+query"] == pytest.approx(84.7, abs=0.5)
    assert iou["night"]["paper"] == pytest.approx(84.3, abs=0.5)
    assert iou["fog"]["base"] == pytest.approx(26.5, abs=0.5) and fused["fog"] == 1.0
    assert iou["fog"]["prior+query"] == pytest.approx(77.3, abs=0.5)


def test_labels_in_another_encoding_and_naming_score_the_same_and_unscored_values_count_for_nothing(
    tmp_path: Path,
) -> None:
    # The same labels in the network's class ids and in Cityscapes' labelIds under Cityscapes' file names
    # (x_leftImg8bit.png, x_gtFine_labelIds.png); half the road is void in the one and "parking" (9, which
    # no class maps to) in the other.
    eng, q, lab = _synthetic_set(tmp_path, 800)
    city_q, city, dense = tmp_path / "q-city", tmp_path / "lab-city", tmp_path / "lab-dense"
    for d in (city_q, city, dense):
        d.mkdir()
    label_ids = np.array([7, 11, 23, 0], dtype=np.uint8)
    for f in sorted(lab.iterdir()):
        truth = np.asarray(Image.open(f), dtype=np.uint8).copy()
        hole = (truth == 0) & (np.arange(truth.shape[1]) < truth.shape[1] // 2)
        assert hole.any()
        Image.fromarray(np.where(hole, 3, truth).astype(np.uint8)).save(dense / f.name)
        (city_q / f"{f.stem}_leftImg8bit.png").write_bytes((q / f.name).read_bytes())
        Image.fromarray(np.where(hole, 9, label_ids[truth])).save(city / f"{f.stem}_gtFine_labelIds.png")
    methods = ["base", "prior", "paper", "prior+query"]
    encodings = (("dense", q, dense, "synthetic"), ("city", city_q, city, "cityscapes"), ("first", q, dense, None))
    run = {
        name: evaluate(eng, qs, labels, tmp_path / name, methods, k=2, l=4, label_map=m, figures=False, progress=False)
        for name, qs, labels, m in encodings
    }
    assert run["city"]["settings"]["label_map"] == "cityscapes" and run["first"]["settings"]["label_map"] == "synthetic"
    for m in methods:
        assert run["city"]["methods"][m] == run["dense"]["methods"][m] == run["first"]["methods"][m], m
    assert [fr["base"] for fr in run["city"]["per_frame"]] == [fr["base"] for fr in run["dense"]["per_frame"]]
    assert run["dense"]["methods"]["base"]["road_iou"] == 100.0  # the network's own labels, half the road unscored
    with pytest.raises(EvaluationError, match="no label map 'kitti'; it has: synthetic, cityscapes"):
        evaluate(eng, q, dense, tmp_path / "x", methods, label_map="kitti", figures=False, progress=False)
    # Cityscapes' names are looked for only where the labels are read as Cityscapes'
    with pytest.raises(EvaluationError, match=r"no label for placeQ_0_leftImg8bit\.png under .*: looked for "
                       r"placeQ_0_leftImg8bit\.png$"):  # fmt: skip
        evaluate(eng, city_q, city, tmp_path / "y", methods, label_map="synthetic", figures=False, progress=False)


def test_a_build_finds_labels_by_cityscapes_names(tmp_path: Path) -> None:
    refs = write_scenes(tmp_path / "refs", 3, "placeA", 0)
    write_scenes(refs, 3, "placeB", 100)
    city_refs, city_labels = tmp_path / "city", tmp_path / "city-labels"
    city_refs.mkdir()
    city_labels.mkdir()
    label_ids = np.array([7, 11, 23, 0], dtype=np.uint8)
    for seed, f in zip((0, 1, 2, 100, 101, 102), sorted(refs.iterdir()), strict=True):  # as write_scenes drew them
        (city_refs / f"{f.stem}_leftImg8bit.png").write_bytes(f.read_bytes())
        truth = scene_and_truth(seed)[1]
        Image.fromarray(label_ids[truth]).save(city_labels / f"{f.stem}_gtFine_labelIds.png")
    net = str(synthetic_torchscript(tmp_path / "net"))
    out = build_index(city_refs, tmp_path / "idx", net, labels=city_labels, gt_priors=True, label_map="cityscapes",
                      progress=False)  # fmt: skip
    assert Engine.from_index(out).index.gt_logits is not None
    (city_labels / f"{sorted(refs.iterdir())[0].stem}_gtFine_labelIds.png").unlink()
    with pytest.raises(UserError, match=r"no label for placeA_0000_leftImg8bit\.png under .*: looked for "
                       r"placeA_0000_leftImg8bit\.png, placeA_0000_gtFine_labelIds\.png"):  # fmt: skip
        build_index(city_refs, tmp_path / "idx2", net, labels=city_labels, gt_priors=True, label_map="cityscapes",
                    progress=False)  # fmt: skip


def test_evaluation_scores_every_class_the_fusion_updates(tmp_path: Path) -> None:
    eng, q, lab = _synthetic_set(tmp_path, 700, fusion_classes=["sky"])
    res = evaluate(eng, q, lab, tmp_path / "out", ["base", "paper"], k=2, l=4, label_map="synthetic",
                   figures=False, progress=False)  # fmt: skip
    assert res["fusion_classes"] == ["road", "sky"]
    assert res["methods"]["base"]["class_iou"] == {"sky": 100.0}  # the labels are the network's own
    assert 0.0 <= res["methods"]["paper"]["class_iou"]["sky"] <= 100.0
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| method | road IoU | change | sky IoU | mIoU |" in md and "The fusion updates road, sky." in md
    assert "| base | 100.0 | +0.0 | 100.0 | 100.0 |" in md


@needs_assets
def test_evaluate_five_real_frames_writes_every_file(tmp_path: Path, camvid: Path, weights_dir: Path) -> None:
    refs = tmp_path / "refs"
    link_frames(camvid, refs, "0006R0_*.png", 6)
    link_frames(camvid, refs, "0016E5_*.png", 6)
    index = build_index(refs, tmp_path / "idx", "espnetv2-s0.5-cityscapes", weights_dir=weights_dir, progress=False)
    q = link_frames(camvid, tmp_path / "q", "Seq05VD_*.png", 5, split="test")
    lab = link_frames(camvid, tmp_path / "lab", "Seq05VD_*.png", 5, split="test", labels=True)
    eng = Engine.from_index(index, weights_dir)
    out = tmp_path / "out"
    res = evaluate(eng, q, lab, out, condition="night", k=3, l=8, progress=False)
    for name in ("results.json", "results.md", "scatter.png", "examples.png"):
        assert (out / name).stat().st_size > 0, name
    assert Image.open(out / "scatter.png").size[0] > 100
    for m in ("base", "dataset-avg", "prior", "paper", "paper-literal", "prior+query"):
        assert math.isfinite(res["methods"][m]["road_iou"]), m
    assert res["settings"]["condition"] == "night" and res["settings"]["n_queries"] == 5
    assert res["model"]["segmenter"]["weights_sha256"].startswith("9412a86a")
    assert "| prior+query |" in (out / "results.md").read_text()


def _encoded(labels: Path, out: Path, values: tuple[int, ...], unscored: int | None = None) -> Path:
    """CamVid label PNGs written in another encoding; with ``unscored``, the bottom 5 rows of road get that value."""
    from app.models.classes import CAMVID_ROAD

    out.mkdir()
    for f in sorted(labels.iterdir()):
        truth = np.asarray(Image.open(f), dtype=np.int64)
        coded = np.asarray(values, dtype=np.int64)[truth]
        if unscored is not None:
            rows = np.nonzero((truth == CAMVID_ROAD).any(axis=1))[0][-5:]
            coded[rows] = np.where(truth[rows] == CAMVID_ROAD, unscored, coded[rows])
        Image.fromarray(coded.astype(np.uint8)).save(out / f.name)
    return out


@needs_assets
@pytest.mark.parametrize("network", ["espnetv2-s0.5-cityscapes", "espnet-camvid"])
def test_real_labels_in_the_cityscapes_encodings_score_as_in_camvids(
    network: str, tmp_path: Path, camvid: Path, weights_dir: Path
) -> None:
    # The same frames with their labels in Cityscapes' labelIds (as gtFine and KITTI store them) and trainIds
    # score as in CamVid's ids, frame by frame. A stretch of road relabelled "parking" (labelId 9, which no
    # class maps to) is left out, as CamVid's void is.
    from app.models import classes as cls

    refs = tmp_path / "refs"
    link_frames(camvid, refs, "0006R0_*.png", 4)
    link_frames(camvid, refs, "0016E5_*.png", 4)
    index = build_index(refs, tmp_path / "idx", network, weights_dir=weights_dir, progress=False)
    eng = Engine.from_index(index, weights_dir)
    q = link_frames(camvid, tmp_path / "q", "Seq05VD_*.png", 3, split="test")
    lab = link_frames(camvid, tmp_path / "lab", "Seq05VD_*.png", 3, split="test", labels=True)
    runs = {
        "camvid": ("camvid", lab),
        "camvid, road rows void": ("camvid", _encoded(lab, tmp_path / "v", tuple(range(12)), cls.CAMVID_VOID)),
        "labelIds": ("cityscapes", _encoded(lab, tmp_path / "c", cls.CAMVID_TO_LABEL_IDS)),
        "labelIds, road rows parking": ("cityscapes", _encoded(lab, tmp_path / "p", cls.CAMVID_TO_LABEL_IDS, 9)),
        "trainIds": ("cityscapes-trainids", _encoded(lab, tmp_path / "t", cls.CAMVID_TO_TRAIN_IDS)),
    }
    methods = ["base", "prior+query"]
    res = {}
    for i, (name, (m, labels)) in enumerate(runs.items()):
        res[name] = evaluate(eng, q, labels, tmp_path / f"out{i}", methods, k=2, l=4, label_map=m, figures=False,
                             progress=False)  # fmt: skip
    road = {name: [r["methods"][x]["road_iou"] for x in methods] for name, r in res.items()}
    frames = {name: [fr["base"] for fr in r["per_frame"]] for name, r in res.items()}
    assert road["labelIds"] == road["trainIds"] == road["camvid"] and 0 < road["camvid"][0] < 100
    assert frames["labelIds"] == frames["trainIds"] == frames["camvid"]
    assert road["labelIds, road rows parking"] == road["camvid, road rows void"] != road["camvid"]
    assert frames["labelIds, road rows parking"] == frames["camvid, road rows void"]


@needs_assets
def test_ground_truth_priors_from_labelids_are_those_from_camvids_ids(
    tmp_path: Path, camvid: Path, weights_dir: Path
) -> None:
    from app.models.classes import CAMVID_TO_LABEL_IDS
    from app.store.reader import ReferenceIndex

    refs = link_frames(camvid, tmp_path / "refs", "0006R0_*.png", 4)
    link_frames(camvid, refs, "0016E5_*.png", 4)
    lab = link_frames(camvid, tmp_path / "lab", "0006R0_*.png", 4, labels=True)
    link_frames(camvid, lab, "0016E5_*.png", 4, labels=True)
    coded = _encoded(lab, tmp_path / "labelids", CAMVID_TO_LABEL_IDS)
    built = {}
    for m, labels in (("camvid", lab), ("cityscapes", coded)):
        out = build_index(refs, tmp_path / m, "espnetv2-s0.5-cityscapes", labels=labels, gt_priors=True, label_map=m,
                          weights_dir=weights_dir, progress=False)  # fmt: skip
        built[m] = ReferenceIndex(out)
    a, b = built["camvid"], built["cityscapes"]
    assert a.gt_logits is not None and b.gt_logits is not None and a.gt_logits.shape[0] == 8
    assert np.array_equal(a.gt_logits, b.gt_logits)  # the same pixels per label, so the same class means
    assert a.manifest["label_map"] == "camvid" and b.manifest["label_map"] == "cityscapes"


@needs_assets
@pytest.mark.parametrize("protocol", ["main", "queries-0006R0", "queries-0016E5"])
def test_accuracy_protocols_never_index_a_query_drive(protocol: str, assets: Path, tmp_path: Path) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("prepare", ROOT / "benchmarks" / "accuracy" / "prepare.py")
    assert spec is not None and spec.loader is not None
    prepare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prepare)
    prepare.main(assets, tmp_path, protocol)

    def drives(group: str) -> set[str]:
        return {p.name.split("_")[0] for p in (tmp_path / group).iterdir()}

    assert drives("refs") and drives("day") and drives("dusk") == {"0001TP"}
    assert not drives("refs") & (drives("day") | drives("dusk"))
    for group in ("refs", "day", "dusk"):  # every frame has its label
        assert sorted(p.name for p in (tmp_path / group).iterdir()) == sorted(
            p.name for p in (tmp_path / f"{group}_labels").iterdir()
        )


@needs_assets
def test_a_protocol_laid_out_again_with_another_selection_holds_only_that_selection(
    assets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a work folder laid out for every frame, then for every 3rd, must evaluate 57 frames, not 171
    import importlib.util

    spec = importlib.util.spec_from_file_location("prepare", ROOT / "benchmarks" / "accuracy" / "prepare.py")
    assert spec is not None and spec.loader is not None
    prepare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prepare)
    prepare.main(assets, tmp_path, "main")
    assert len(list((tmp_path / "day").iterdir())) == 171
    capsys.readouterr()
    prepare.main(assets, tmp_path, "main", every=3, every_ref=4)
    said = capsys.readouterr().out
    assert "day: 57 frames in" in said and "(114 left from another selection removed)" in said
    for group, n in (("day", 57), ("refs", 102), ("dusk", 21)):
        assert len(list((tmp_path / group).iterdir())) == n == len(list((tmp_path / f"{group}_labels").iterdir()))


def test_protocol_layout_refuses_a_folder_without_the_asset_index(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "accuracy" / "prepare.py"), str(tmp_path),
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert run.returncode == 1 and "camvid/index.csv not found" in run.stderr
    assert not (tmp_path / "out").exists()  # nothing laid out


def test_references_as_another_camera_takes_them_are_its_frames_and_labels(tmp_path: Path) -> None:
    # a fleet's index of its own camera (NOTES 14.4): each reference and its label through the same camera
    from benchmarks.accuracy.run_table import _camera_references

    rng = np.random.default_rng(0)
    (tmp_path / "refs").mkdir()
    (tmp_path / "refs_labels").mkdir()
    frames = {}
    for name in ("a_f1.png", "b_f2.png"):
        img = rng.integers(0, 256, (360, 480, 3), dtype=np.uint8)
        label = rng.integers(0, 12, (360, 480), dtype=np.uint8)
        Image.fromarray(img).save(tmp_path / "refs" / name)
        Image.fromarray(label).save(tmp_path / "refs_labels" / name)
        frames[name] = (img, label)
    assert _camera_references(tmp_path, "none") == (tmp_path / "refs", tmp_path / "refs_labels")
    out, labels = _camera_references(tmp_path, "wide")
    assert (out, labels) == (tmp_path / "refs-wide", tmp_path / "refs-wide_labels")
    for name, (img, label) in frames.items():  # the centred 145 of 360 rows (3.3:1), label alike
        assert np.array_equal(np.asarray(Image.open(out / name)), img[107:252])
        assert np.array_equal(np.asarray(Image.open(labels / name)), label[107:252])
    (tmp_path / "refs" / "b_f2.png").unlink()  # another selection: its folders hold only that selection
    _camera_references(tmp_path, "wide")
    assert [p.name for p in out.iterdir()] == ["a_f1.png"] == [p.name for p in labels.iterdir()]


def test_compare_runs_puts_each_cell_beside_its_counterpart_and_finds_the_largest_change(tmp_path: Path) -> None:
    def run(tag: str, method: str, day: float, night: float | None) -> None:
        cells: dict[str, object] = {"clean day": {method: {"road_iou": day, "miou": 50.0}, "_timing_ms": {}}}
        if night is not None:
            cells["night"] = {method: {"road_iou": night, "miou": 9.0}}
        (tmp_path / tag).mkdir(exist_ok=True)
        (tmp_path / tag / "summary.json").write_text(json.dumps({"networks": {"net": cells}}))

    def compare(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "benchmarks.accuracy.compare_runs", "--results", str(tmp_path), *extra],
            capture_output=True, text=True,
        )  # fmt: skip

    run("fp32", "base", 85.64, 10.09)
    run("fp16", "base", 85.61, None)  # a cell the second run lacks
    out = compare("--tags", "fp32,fp16")
    assert out.returncode == 0, out.stderr
    assert "| net | clean day | base | 85.64 (mIoU 50.00) | 85.61 (mIoU 50.00) | 0.03 |" in out.stdout
    assert "| net | night | base | 10.09 (mIoU 9.00) | - | 0.00 |" in out.stdout
    assert "_timing_ms" not in out.stdout
    assert out.stdout.rstrip().endswith("largest change of road IoU against fp32: 0.03")
    missing = compare("--tags", "fp32,bf16")
    assert missing.returncode == 1
    assert "bf16/summary.json not found: run run_table.py --tag bf16 first" in missing.stderr

    # with the per-frame records: a step of the default's decision (another eighth, or the prior used where it
    # was not) counts, step 6's continuous weight moving a little does not; and frames moved by more than 1
    weights = {"fp32": (0.25, 0.099, 0.0, 0.5), "fp16": (0.375, 0.098, 0.125, 0.5)}
    ious = {"fp32": (50.0, 90.0, 10.0, 70.0), "fp16": (52.0, 90.1, 10.5, 68.5)}
    for tag in ("fp32", "fp16"):
        run(tag, "prior+query", 85.64 if tag == "fp32" else 85.61, 10.09 if tag == "fp32" else None)
        folder = tmp_path / "work" / f"eval-{tag}" / "net" / "clean_day"
        folder.mkdir(parents=True)
        frames = [{"name": f"f{i}", "prior+query": iou, "evidence": {"prior_weight": w}}
                  for i, (w, iou) in enumerate(zip(weights[tag], ious[tag], strict=True))]  # fmt: skip
        (folder / "results.json").write_text(json.dumps({"per_frame": frames}))
    framed = compare("--tags", "fp32,fp16", "--work", str(tmp_path / "work"))
    assert framed.returncode == 0, framed.stderr
    assert "| 0.03 | fp16: decided otherwise 2, moved > 1 IoU 2 of 4 |" in framed.stdout
    night = "| net | night | prior+query | 10.09 (mIoU 9.00) | - | 0.00 | fp16: no records of fp32 and fp16 in --work |"
    assert night in framed.stdout


def test_a_place_rule_for_the_queries_leaves_their_own_places_references_out(tmp_path: Path) -> None:
    """`evaluate --place-pattern`: where the queries' names carry their place in another way than the
    references', the rule given finds it, and that place's references are never retrieved for them."""
    import app.cli

    eng, q, lab = _synthetic_set(tmp_path, 0)  # the queries are placeA's own first frames, renamed
    for f in sorted(q.iterdir()):
        f.rename(q / f.name.replace("placeQ_", "placeA-q"))
        (lab / f.name).rename(lab / f.name.replace("placeQ_", "placeA-q"))
    place_a = {r.id for r in eng.index.references if r.place == "placeA"}
    kw = dict(methods=["prior+query"], k=2, l=4, label_map="synthetic", figures=False, progress=False)
    plain = evaluate(eng, q, lab, tmp_path / "plain", **kw)  # type: ignore[arg-type]
    ruled = evaluate(eng, q, lab, tmp_path / "ruled", place_pattern="^(placeA)", **kw)  # type: ignore[arg-type]
    assert any(set(fr["neighbours"]) & place_a for fr in plain["per_frame"])  # its own frames, found
    assert all(not set(fr["neighbours"]) & place_a for fr in ruled["per_frame"])
    out = tmp_path / "cli"
    assert app.cli.main(["evaluate", "--index", str(eng.index.root), "--queries", str(q), "--labels", str(lab),
                         "--label-map", "synthetic", "--k", "2", "--l", "4", "--no-figures", "--methods",
                         "prior+query", "--place-pattern", "^(placeA)", "--out", str(out)]) == 0  # fmt: skip
    saved = json.loads((out / "results.json").read_text())["per_frame"]
    assert [fr["neighbours"] for fr in saved] == [fr["neighbours"] for fr in ruled["per_frame"]]

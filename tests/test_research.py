"""Every research script runs, on a small copy of the Table I protocol, so that a change to the product's
public API cannot break one unseen (research/README.md). Each is run as its README says, as a module from
the repository root; the figures it prints are not checked here (NOTES.md cites the full runs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

NET = "espnet-camvid"  # the smallest network; every script takes it
#: Every 12th query frame and every 3rd reference (136 references: 34 of 0006R0, so that l = 20 neighbours
#: from another place exist for each); 6 dusk and 15 day queries.
SMALL = ["--every", "12", "--every-ref", "3", "--networks", NET, "--tag", "smoke"]


def _run(module: str, *args: str | Path, timeout: float = 300) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    assert done.returncode == 0, f"{module} failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.fixture(scope="module")
def work(assets: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Table I command's --work on the small copy: the protocol's folders, the index, per-frame results."""
    w = tmp_path_factory.mktemp("research-work")
    out = _run("benchmarks.accuracy.run_table", "--assets", assets, "--work", w, "--results", w / "results", *SMALL)
    assert "**Prior+Query (this product's default)**" in out and "coverage test as the trigger" in out
    return w


@pytest.fixture(scope="module")
def explore(work: Path, assets: Path) -> Path:
    _run("research.probes.explore_evidence", "--work", work, "--assets", assets, "--out", work / "explore",
         "--networks", NET)  # fmt: skip
    return work / "explore"


@pytest.fixture(scope="module")
def gate_work(work: Path, assets: Path) -> Path:
    """A finished ingestion run in small, as gate_replay reads one: a geometry-calibrated copy of the small index
    as the seed, four band frames (two clear, two at night) judged by `index ingest`, and their kinds."""
    import hashlib
    import io
    import json
    import shutil

    from PIL import Image

    from app.evaluation.cameras import query_frame
    from app.spool import Spool
    from benchmarks.accuracy.ingest_protocol import BAND, CAMERA
    from index_builder.calibrate import calibrate_geometry
    from index_builder.ingest import ingest

    g = work / "gate-replay"
    if (g / "proposal-kinds.json").is_file():
        return g
    shutil.copytree(work / f"index-{NET}-thumbnail", g / "seed")
    calibrate_geometry(g / "seed", BAND, "wide stand-in", progress=False)
    spool, kinds = Spool(g / "spool").ensure(), {}
    refs = sorted((work / "data" / "refs").iterdir())[:2]
    for f in refs:
        for kind in ("clear", "night"):
            img = query_frame(f, work / "data" / "refs_labels" / f.name, f.name, CAMERA, "none" if kind == "clear"
                              else kind, 3, 0)[0]  # fmt: skip
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, "PNG")
            body = buf.getvalue()
            spool.propose(body, "PNG", img.shape[:2], "smoke", "2026-12-01T09:00:00+00:00", "elsewhere", None, CAMERA)
            kinds[hashlib.sha256(body).hexdigest()] = kind
    ingest(g / "ingested", g / "spool", weights_dir=assets / "weights", seed=g / "seed", progress=False)
    (g / "proposal-kinds.json").write_text(json.dumps(kinds))
    return g


def _args(name: str, work: Path, assets: Path, explore: Path) -> list[str | Path]:
    w, a, e, idx = ["--work", work], ["--assets", assets], ["--explore", explore], work / f"index-{NET}-thumbnail"
    # fmt: off
    return {
        "agreement": e,
        "confidence_calibration": [*e, "--index", idx, *a],
        "confidence_floor": [*w, *a, "--network", NET, "--cells", "dusk:none,day:night"],
        "confidence_rules": [*w, *a, "--network", NET],
        "default_paths": [*w, "--tag", "smoke"],
        "domain_signals": [*w, "--network", NET, "--tags", "smoke", "--columns", "clean day,night"],
        "diverse_template": ["--index", idx, "--data", work / "data", "--weights-dir", assets / "weights",
                             "--limit", "2", "--pool", "40"],
        "drive_shift": [*w, *a, "--explore", f"main={explore}", "--networks", NET],
        "flip": [*w, *a, "--network", NET, "--limit", "6"],  # two forwards a frame: 6 references, 6 queries a column
        "frame_probes": [*w, *a, "--probe", "weights", "--cells", f"main/{NET}/clean_day"],
        "gate_replay": ["--work", work / "gate-replay"],
        "gentle_fusion": [*w, *a, "--network", NET],
        "held_out_cells": ["--tag", "smoke", "--results", work / "results", *w, "--against", "smoke"],
        "layout": [*w, *a, "--network", NET],
        "look_screen": [*w, "--index", idx, "--severities", "1", "--columns", "clean day,real dusk,fog"],
        "partial_failure": ["--tags", "smoke", "--results", work / "results", *w],
        "partition_tests": [*w, *a, "--network", NET, "--cells", "dusk:none,day:night", "--limit", "3"],
        "road_coverage": [*w, *a, "--network", NET],
        "score_rules": e,
        "sky_stage": [*w, *a, "--network", NET],
        "template_alignment": [*w, *a, "--cells", f"{NET}/clean_day"],
        "window_retrieval": [*w, *a, "--network", NET, "--limit", "3"],
    }[name]
    # fmt: on


SCRIPTS = sorted(p.stem for p in (REPO / "research" / "probes").glob("*.py") if p.stem != "__init__")


def test_every_script_has_a_smoke_run() -> None:
    """A new script comes with its arguments here (explore_evidence runs as the fixture)."""
    names = {"agreement", "confidence_calibration", "confidence_floor", "confidence_rules", "default_paths",
             "diverse_template", "domain_signals", "drive_shift", "flip", "frame_probes", "gate_replay",
             "gentle_fusion", "held_out_cells", "layout", "look_screen", "partial_failure", "partition_tests",
             "road_coverage",
             "score_rules", "sky_stage", "template_alignment", "window_retrieval"}  # fmt: skip
    assert set(SCRIPTS) == names | {"explore_evidence"}


@pytest.mark.parametrize("name", [s for s in SCRIPTS if s != "explore_evidence"])
def test_the_script_runs(name: str, work: Path, assets: Path, explore: Path, gate_work: Path) -> None:
    out = _run(f"research.probes.{name}", *_args(name, work, assets, explore))
    assert out.strip(), f"{name} printed nothing"


def test_the_protocols_proposals_of_some_kinds_are_those_of_the_whole_set(tmp_path: Path) -> None:
    """`ingest_protocol --check-details` renders only the kinds it needs to name the frames the check refused;
    they are byte for byte the proposals the run made, so a refused frame's kind is found by its hash."""
    from PIL import Image

    from benchmarks.accuracy.ingest_protocol import proposals
    from tests.helpers import scene_and_truth

    (tmp_path / "refs").mkdir()
    (tmp_path / "refs_labels").mkdir()
    for i in range(7):  # frames 0 and 6 carry every kind, 2 and 4 the clear and declared ones
        img, truth = scene_and_truth(40 + i, 120, 160)
        Image.fromarray(img).save(tmp_path / "refs" / f"0006R0_f{i:05d}.png")
        Image.fromarray(truth).save(tmp_path / "refs_labels" / f"0006R0_f{i:05d}.png")
    every = proposals(tmp_path, "0006R0", seed=1)
    some = proposals(tmp_path, "0006R0", seed=1, kinds={"clear", "saturate", "night+fog"})
    assert some == [p for p in every if p[0] in {"clear", "saturate", "night+fog"}]
    assert [k for k, _, _ in some].count("clear") == 4 and [k for k, _, _ in some].count("saturate") == 2
    assert len({body for _, _, body in every}) == len(every)  # no two proposals alike

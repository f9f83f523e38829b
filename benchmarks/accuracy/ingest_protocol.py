"""The ingestion protocol (benchmarks/accuracy/TABLE.md, "Ingestion"): the wide stand-in camera's frames
proposed drive by drive through POST /references, judged by `simplace index ingest`, and the default's cells
on a held-out drive after each batch.

    python -m benchmarks.accuracy.ingest_protocol --assets ../shared/assets --work /tmp/simplace-ingest

Everything through the product's public interfaces: the service's app (its endpoint, in process), the index
commands' functions, `evaluate`. Writes <work>/ingest-protocol.json (``--out``) and prints TABLE.md's rows.
``--leaks`` then measures what the condition frames that passed the gate do, on a finished run's folder
(<work>/ingest-leaks.json), ``--without night,saturate`` what each named kind does alone
(<work>/ingest-without.json), and ``--curve 60,110,160`` how the cells grow with the frames ingested: the
ingested index cut to its first N references in capture order, as the traffic brought them
(<work>/ingest-curve.json). ``--check`` runs the protocol with the publish check (``index ingest --check-queries``):
the frames of the proposed drives that are never proposed (every 6th from the 4th), through the band, labelled,
under the check's default conditions (TABLE.md, "The publish check").
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import io
import json
import shutil
import time
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from PIL import Image

from app.defaults import DEFAULT_GATE_FRAME_TESTS, GATE_FRAME_TESTS
from app.engine import Engine
from app.evaluation.cameras import query_frame
from app.evaluation.check import PublishCheck
from app.evaluation.evaluate import evaluate
from app.main import create_app
from app.settings import Settings
from app.spool import Spool
from app.store.format import MANIFEST, resolve_index
from app.store.reader import ReferenceIndex
from benchmarks.accuracy import prepare
from index_builder.build import build_index
from index_builder.calibrate import calibrate_geometry
from index_builder.grow import remove_references
from index_builder.ingest import ingest, not_ready

NETWORK = "espnetv2-s2.0-cityscapes"
CAMERA = "wide"
BAND = (145, 480)  # a 480x360 frame through the 3.3:1 band
DRIVES = ("0006R0", "0016E5")
DECLARED = ("night", "fog", "snow")
UNSEEN = ("rain", "frost", "motion_blur", "gaussian_noise", "contrast")
#: Held out from the second and third gates' design (TABLE.md, "The second gate"; seen since): every 6th frame too.
HELD_OUT = ("spatter", "defocus_blur", "brightness", "zoom_blur")
#: Held out from the fourth gate's design (TABLE.md, "The fourth gate"): the library's conditions no gate was run on.
HELD_OUT_4 = ("jpeg_compression", "pixelate", "elastic_transform", "shot_noise", "speckle_noise", "saturate",
              "gaussian_blur", "glass_blur")  # fmt: skip
#: Held out from the fifth gate's design (TABLE.md, "The fifth gate"): the combined conditions no gate was run on.
HELD_OUT_5 = ("night+rain", "fog+gaussian_noise")
#: Held out from the sixth gate's design (TABLE.md, "The sixth gate"): combined conditions no gate was run on, and
#: in batch 2 every 2nd real dusk frame (drive 0001TP, a place no reference is of).
HELD_OUT_6 = ("snow+motion_blur", "rain+contrast", "night+fog")
DUSK = "real dusk"
COLUMNS = (("clean day", "none"), ("night", "night"), ("snow", "snow"))
KEY = "protocol-key"


def _png(img: Any) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


#: Where a run keeps how its proposals were made (``--proposal-seed``, ``--dusk-offset``), for the later modes.
PROPOSING = "proposal-settings.json"


def proposals(data: Path, drive: str, seed: int = 0, kinds: set[str] | None = None) -> list[tuple[str, str, bytes]]:
    """(kind, name, PNG) of one drive's proposals: clear, the declared conditions, the unseen ones (rendered with
    ``seed``); only those of ``kinds`` where given."""
    frames = sorted(f for f in (data / "refs").iterdir() if f.name.startswith(drive))
    out = []
    for i, f in enumerate(frames):
        label = data / "refs_labels" / f.name
        made = [*(["clear", *DECLARED] if i % 2 == 0 else [])]
        made += [*UNSEEN, *HELD_OUT, *HELD_OUT_4, *HELD_OUT_5, *HELD_OUT_6] if i % 6 == 0 else []
        for kind in made:
            if kinds is None or kind in kinds:
                cond = "none" if kind == "clear" else kind
                out.append((kind, f.name, _png(query_frame(f, label, f.name, CAMERA, cond, 3, seed)[0])))
    return out


def check_details(work: Path, out_name: str, weights: Path) -> dict[str, Any]:
    """What the publish check of a finished ``--check`` run (its results file ``out_name``) did: per staged
    round, its figures, which frames it refused (by kind) and, per condition and check drive, the check frames'
    mean change of frame road IoU, and the held-out drive's cells with each staged version (never used by the
    check: what publishing it would have given)."""
    made = json.loads((work / PROPOSING).read_text())
    spool = Spool(work / "spool")
    refused = {}
    for f in sorted(spool.verdicts.glob("*.json")):
        v = json.loads(f.read_text())
        if v.get("reason") == "batch_harms":
            refused[f.stem] = v["details"]
    result = json.loads((work / out_name).read_text())
    wanted = {kind for b in result["batches"] for kind, g in b["gate"].items() if "batch_harms" in g}
    by_hash: dict[str, str] = {}
    for drive in DRIVES:
        for kind, _, body in proposals(work / "data", drive, int(made["proposal_seed"]), wanted):
            by_hash[hashlib.sha256(body).hexdigest()] = kind
    for kind, _, body in dusk_proposals(work / "data", int(made["dusk_offset"])):
        by_hash[hashlib.sha256(body).hexdigest()] = kind
    kinds = {}
    for pid in refused:
        p = spool.proposal(pid)
        kinds[pid] = by_hash.get(p.sha256, "unknown") if p is not None else "unknown"
    rounds = []
    for b in result["batches"]:
        rounds += b["report"].get("check", {}).get("rounds", [])
    cache = next((work / "spool" / "checks").iterdir())
    seed_sha = ReferenceIndex(work / "seed", verify=False).identity["manifest_sha256"][:16]
    before = json.loads((cache / f"{seed_sha}.json").read_text())
    out: dict[str, Any] = {"rounds": []}
    for r in rounds:
        sha = ReferenceIndex(work / "ingested" / "versions" / str(r["version"]), verify=False).identity[
            "manifest_sha256"][:16]  # fmt: skip
        after = json.loads((cache / f"{sha}.json").read_text())
        change: dict[str, dict[str, float]] = {}
        for c, frames in after["frames"].items():
            for drive in DRIVES:
                d = [a - before["frames"][c][n] for n, a in frames.items()
                     if n.startswith(drive) and a is not None and before["frames"][c][n] is not None]  # fmt: skip
                change.setdefault(c, {})[drive] = round(sum(d) / max(len(d), 1), 2)
        blamed: dict[str, int] = {}
        for pid, det in refused.items():
            if det.get("staged_version") == r["version"]:
                blamed[kinds[pid]] = blamed.get(kinds[pid], 0) + 1
        # diagnostic only: what the staged version would have given on the held-out drive, had it been published
        staged = cells(work / "ingested" / "versions" / str(r["version"]), work / "data", work, weights)
        out["rounds"].append({**r, "refused_by_kind": dict(sorted(blamed.items())), "mean_frame_change": change,
                              "held_out_cells_if_published": staged})  # fmt: skip
    held: dict[str, int] = {}
    for pid, det in refused.items():
        if "held_version" in det:
            held[kinds[pid]] = held.get(kinds[pid], 0) + 1
    out["held_by_kind"] = dict(sorted(held.items()))
    return out


def check_frames(data: Path, out: Path) -> PublishCheck:
    """The publish check's frames: of each proposed drive, every 6th frame from the 4th (never proposed: the
    proposals are the even frames), through the band, with their labels; their place is their drive."""
    queries, labels = out / "queries", out / "labels"
    if not queries.is_dir():
        queries.mkdir(parents=True)
        labels.mkdir(parents=True)
        for drive in DRIVES:
            frames = sorted(f for f in (data / "refs").iterdir() if f.name.startswith(drive))
            for f in frames[3::6]:
                img, truth = query_frame(f, data / "refs_labels" / f.name, f.name, CAMERA)
                Image.fromarray(img).save(queries / f.name)
                Image.fromarray(truth.astype("uint8")).save(labels / f.name)
    return PublishCheck(queries, labels, label_map="camvid", place_pattern="^(.+?)_")


def dusk_proposals(data: Path, offset: int = 0) -> list[tuple[str, str, bytes]]:
    """(kind, name, PNG) of every 2nd real dusk frame through the band, from the ``offset``-th (0 or 1)."""
    frames = sorted((data / "dusk").iterdir())[offset::2]
    return [(DUSK, f.name, _png(query_frame(f, data / "dusk_labels" / f.name, f.name, CAMERA)[0])) for f in frames]


def cells(index: Path, data: Path, out: Path, weights: Path) -> dict[str, Any]:
    """base and default road IoU of the held-out drive through the band, per column."""
    eng = Engine.from_index(index, weights, verify=False)
    eng.prepare()
    res = {}
    queries = out / "queries"
    if not queries.is_dir():  # every 3rd day frame of Seq05VD, as TABLE.md's wide sections
        (out / "queries").mkdir(parents=True)
        (out / "queries_labels").mkdir(parents=True)
        for j, f in enumerate(sorted((data / "day").iterdir())):
            if j % 3 == 0:
                shutil.copy(f, queries / f.name)
                shutil.copy(data / "day_labels" / f.name, out / "queries_labels" / f.name)
    for col, cond in COLUMNS:
        r = evaluate(eng, queries, out / "queries_labels", out / f"eval-{index.name}" / col.replace(" ", "_"),
                     methods=["base", "prior+query"], condition=cond, severity=3, seed=0, label_map="camvid",
                     figures=False, progress=False, camera=CAMERA)  # fmt: skip
        res[col] = {m: round(float(v["road_iou"]), 1) for m, v in r["methods"].items()}
    return res


def kinds_of(work: Path, index: ReferenceIndex) -> dict[str, str]:
    """Reference name -> the kind of frame it was proposed as (clear, or its condition)."""
    made = json.loads((work / PROPOSING).read_text()) if (work / PROPOSING).is_file() else {}
    seed, offset = int(made.get("proposal_seed", 0)), int(made.get("dusk_offset", 0))
    every = [*(x for d in DRIVES for x in proposals(work / "data", d, seed)), *dusk_proposals(work / "data", offset)]
    by_hash = {hashlib.sha256(body).hexdigest(): kind for kind, _, body in every}
    spool = Spool(work / "spool")
    out = {}
    for r in index.references:
        p = spool.proposal(Path(r.name).stem)
        out[r.name] = by_hash.get(p.sha256, "unknown") if p is not None else "not ingested"
    return out


def top_k_shares(work: Path, index_path: Path, kinds: dict[str, str], weights: Path) -> dict[str, Any]:
    """Per column, the share of the queries' top-k neighbours that were ingested under a condition."""
    eng = Engine.from_index(index_path, weights, verify=False)
    queries = sorted((work / "queries").iterdir())
    res: dict[str, Any] = {}
    for col, cond in COLUMNS:
        counts: dict[str, int] = {}
        total = 0
        for f in queries:
            img = query_frame(f, work / "queries_labels" / f.name, f.name, CAMERA, cond, 3, 0)[0]
            for n in eng.analyse(img).top_k:
                kind = kinds[eng.index.references[n.id].name]
                counts[kind] = counts.get(kind, 0) + 1
                total += 1
        res[col] = {"top_k": total, "by_kind": dict(sorted(counts.items())),
                    "condition_share": round(1 - counts.get("clear", 0) / total, 3)}  # fmt: skip
    return res


def leaks(work: Path, weights: Path) -> dict[str, Any]:
    """What the condition frames that passed the gate do (TABLE.md, "The third gate"): the kinds of the ingested
    references (recovered from their bytes), the share of each column's queries' top k that are condition
    frames, and the cells of a copy of the ingested index without them (a further version: the clear frames)."""
    ingested = ReferenceIndex(work / "ingested")
    kinds = kinds_of(work, ingested)
    mix: dict[str, int] = {}
    for k in kinds.values():
        mix[k] = mix.get(k, 0) + 1
    result: dict[str, Any] = {"references": dict(sorted(mix.items())),
                              "ingested": top_k_shares(work, work / "ingested", kinds, weights)}  # fmt: skip
    result["clear_only"] = _cells_without(work, weights, "clear-only", [n for n, k in kinds.items() if k != "clear"])
    return result


def _cells_without(work: Path, weights: Path, name: str, gone: list[str]) -> dict[str, Any]:
    """The cells of a copy of the ingested index (``ingested-<name>``) without the references ``gone``."""
    copy = work / f"ingested-{name}"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(work / "ingested", copy)
    remove_references(copy, references=gone, progress=False)
    return {"references": len(ReferenceIndex(copy)), "cells": cells(copy, work / "data", work, weights)}


def without(work: Path, weights: Path, kinds_out: list[str]) -> dict[str, Any]:
    """Which leaked kind does what: per named kind, the cells of a copy of the ingested index without the
    references proposed as that kind (the others kept)."""
    ingested = ReferenceIndex(work / "ingested")
    kinds = kinds_of(work, ingested)
    result: dict[str, Any] = {}
    for kind in kinds_out:
        gone = [n for n, k in kinds.items() if k == kind]
        if not gone:
            raise SystemExit(f"no ingested reference was proposed as {kind!r}: {sorted(set(kinds.values()))}")
        result[kind] = {"removed": len(gone), **_cells_without(work, weights, f"without-{kind}", gone)}
        print(kind, json.dumps(result[kind]), flush=True)
    return result


def curve(work: Path, weights: Path, sizes: list[int]) -> dict[str, Any]:
    """The cells of the ingested index cut to its first N ingested references by capture time (the order the
    traffic brought them), per N; where a cut is not ready to serve (one place) the seed serves, as declared."""
    ingested = ReferenceIndex(work / "ingested")
    kinds = kinds_of(work, ingested)
    spool = Spool(work / "spool")
    when = {}
    for r in ingested.references:
        p = spool.proposal(Path(r.name).stem)
        assert p is not None, r.name
        when[r.name] = p.captured_at
    order = sorted(when, key=lambda n: when[n])
    result: dict[str, Any] = {}
    for n in sizes:
        if not 0 < n < len(order):
            raise SystemExit(f"a cut keeps 1 to {len(order) - 1} of the {len(order)} ingested references, got {n}")
        kept = order[:n]
        mix: dict[str, int] = {}
        for name in kept:
            mix[kinds[name]] = mix.get(kinds[name], 0) + 1
        copy = work / f"ingested-first-{n}"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(work / "ingested", copy)
        remove_references(copy, references=order[n:], progress=False)
        idx = ReferenceIndex(copy)
        why = not_ready(idx)
        row: dict[str, Any] = {"references": len(idx), "places": len(set(idx.places.tolist())),
                               "by_kind": dict(sorted(mix.items())), "not_ready": why,
                               "serving": "seed" if why else copy.name}  # fmt: skip
        row["cells"] = cells(work / "seed" if why else copy, work / "data", work, weights)
        result[str(n)] = row
        print(n, json.dumps(row), flush=True)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", default="ingest-protocol.json", help="the results file's name, in --work")
    ap.add_argument(
        "--leaks",
        action="store_true",
        help="only what the ingested condition frames do, on a finished run's --work (ingest-leaks.json)",
    )
    ap.add_argument(
        "--without",
        metavar="KINDS",
        help="only the cells of a finished run's ingested index without each named kind (comma-separated, e.g. "
        "night,saturate), one at a time (ingest-without.json)",
    )
    ap.add_argument(
        "--curve",
        metavar="SIZES",
        help="only the cells of a finished run's ingested index cut to its first N references in capture order, "
        "per N (comma-separated, e.g. 60,110,160; ingest-curve.json)",
    )
    ap.add_argument("--proposal-seed", type=int, default=0, help="the seed the conditions' renderings are made with")
    ap.add_argument(
        "--dusk-offset",
        type=int,
        choices=(0, 1),
        default=0,
        help="which half of the real dusk frames is proposed: every 2nd from the first (0) or second (1)",
    )
    ap.add_argument(
        "--frame-tests",
        choices=GATE_FRAME_TESTS,
        default=DEFAULT_GATE_FRAME_TESTS,
        help="the gate's frame tests (`index ingest --frame-tests`)",
    )
    ap.add_argument(
        "--check", action="store_true", help='ingest with the publish check (TABLE.md, "The publish check")'
    )
    ap.add_argument(
        "--check-details",
        action="store_true",
        help="only what a finished --check run's publish check did, per round (ingest-check-details.json)",
    )
    args = ap.parse_args()
    work, weights = args.work, args.assets / "weights"
    if args.without:
        found = without(work, weights, [k.strip() for k in args.without.split(",") if k.strip()])
        (work / "ingest-without.json").write_text(json.dumps(found, indent=2))
        return
    if args.curve:
        found = curve(work, weights, [int(n) for n in args.curve.split(",") if n.strip()])
        (work / "ingest-curve.json").write_text(json.dumps(found, indent=2))
        return
    if args.check_details:
        found = check_details(work, args.out, weights)
        (work / "ingest-check-details.json").write_text(json.dumps(found, indent=2))
        print(json.dumps(found, indent=2))
        return
    if args.leaks:
        found = leaks(work, weights)
        (work / "ingest-leaks.json").write_text(json.dumps(found, indent=2))
        print(json.dumps(found, indent=2))
        return
    data = work / "data"
    if not (data / "refs").is_dir():
        prepare.main(args.assets, data)
    seed = work / "seed"
    if not (resolve_index(seed) / MANIFEST).is_file():
        build_index(data / "refs", seed, NETWORK, "encoder-grid", weights_dir=weights, progress=False)
        calibrate_geometry(seed, BAND, "wide stand-in", progress=False)
    made = {"proposal_seed": args.proposal_seed, "dusk_offset": args.dusk_offset}
    (work / PROPOSING).write_text(json.dumps(made))
    check = check_frames(data, work / "check") if args.check else None
    result: dict[str, Any] = {"network": NETWORK, "camera": CAMERA, "frame_tests": args.frame_tests, **made,
                              "check": None if check is None else len(list(check.queries.iterdir())),
                              "batches": []}  # fmt: skip
    t0 = time.perf_counter()
    result["before"] = cells(seed, data, work, weights)
    print("before:", result["before"], flush=True)
    ingested, spool = work / "ingested", work / "spool"
    app = create_app(Settings(index=seed, api_keys=f"{KEY}:ingest", ingest_dir=spool, verify_index=False))
    kinds: dict[str, str] = {}
    clock = _dt.datetime(2026, 12, 1, 9, 0, tzinfo=_dt.UTC)
    for b, drive in enumerate(DRIVES, start=1):
        batch = [(drive, x) for x in proposals(data, drive, args.proposal_seed)]
        if b == len(DRIVES):  # the held-out real dusk frames, of their own place
            batch += [("0001TP", x) for x in dusk_proposals(data, args.dusk_offset)]
        with TestClient(app) as c:
            for place, (kind, _, body) in batch:
                clock += _dt.timedelta(seconds=1)
                where = {"place": place, "captured_at": clock.isoformat(), "camera": CAMERA}
                r = c.post("/references", content=body, params=where,
                           headers={"Authorization": f"Bearer {KEY}", "Content-Type": "image/png"})  # fmt: skip
                assert r.status_code == 202, r.text
                kinds[r.json()["id"]] = kind
        report = ingest(ingested, spool, weights_dir=weights, seed=seed, progress=False, frame_tests=args.frame_tests,
                        check=check)  # fmt: skip
        gate: dict[str, dict[str, int]] = {}
        s = Spool(spool)
        for pid, kind in kinds.items():
            v = s.verdict(pid) or {}
            g = gate.setdefault(kind, {})
            key = "accepted" if v.get("status") == "accepted" else str(v.get("reason"))
            g[key] = g.get(key, 0) + 1
        grown = ReferenceIndex(ingested)
        # as declared (TABLE.md, "Ingestion"): the ingested index serves once its tests reach alpha (20 values at
        # 0.05) and it holds two places (the product's ``not_ready``); the seed until then
        serving = ingested if not_ready(grown) is None else seed
        row = {
            "batch": b,
            "drive": drive,
            "report": report,
            "gate": gate,
            "serving": serving.name,
            "references": len(grown),
            "cells": cells(serving, data, work, weights),
        }
        result["batches"].append(row)
        print(json.dumps(row), flush=True)
    # by hand: the same accepted frames, built as an index
    by_hand = work / "by-hand"
    if not (resolve_index(by_hand) / MANIFEST).is_file():
        folder = work / "accepted-frames"
        shutil.rmtree(folder, ignore_errors=True)
        (folder / "ingest").mkdir(parents=True)
        rows = ["image,place,lat,lon"]
        for r in ReferenceIndex(ingested).references:
            p = s.proposal(Path(r.name).stem)
            assert p is not None
            shutil.copy(s.image_path(p), folder / r.name)
            rows.append(f"{Path(r.name).name},{r.place},,")
        (work / "accepted-frames.csv").write_text("\n".join(rows) + "\n")
        build_index(folder, by_hand, NETWORK, "encoder-grid", meta=work / "accepted-frames.csv", weights_dir=weights,
                    progress=False)  # fmt: skip
    result["by_hand"] = cells(by_hand, data, work, weights)
    own = work / "own-camera"
    if not (resolve_index(own) / MANIFEST).is_file():
        folder = work / "refs-wide"
        folder.mkdir(exist_ok=True)
        for f in sorted((data / "refs").iterdir()):
            Image.fromarray(query_frame(f, data / "refs_labels" / f.name, f.name, CAMERA)[0]).save(folder / f.name)
        build_index(folder, own, NETWORK, "encoder-grid", weights_dir=weights, progress=False)
    result["own_camera"] = {"references": len(ReferenceIndex(own)), "cells": cells(own, data, work, weights)}
    result["seconds"] = round(time.perf_counter() - t0)
    (work / args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "batches"}, indent=2))


if __name__ == "__main__":
    main()

"""Lay out an evaluation protocol's folders (METHOD.md) as symlinks into the asset folder.

Protocol ``main`` (Table I):

    refs/        day frames of 0006R0 and 0016E5 (train + val): 406 references
    refs_labels/ their labels
    dusk/ dusk_labels/   the 0001TP frames present (62, real dusk)
    day/  day_labels/    Seq05VD test (171, clean day; synthetic conditions are applied to these)

Protocols ``queries-0006R0`` and ``queries-0016E5`` (held-out checks on other real frames): the day
queries are another drive and the references are the day frames of the other two day drives. 0006R0:
101 frames, one second apart, brighter than the rest; references 0016E5 (train + val) and Seq05VD, 476.
0016E5: its 204 train frames, spread over the whole drive (its val frames are one 7 s burst inside it);
references 0006R0 and Seq05VD, 272. The dusk queries stay 0001TP.

Usage: python -m benchmarks.accuracy.prepare ASSETS_DIR OUT_DIR [PROTOCOL]
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Callable
from pathlib import Path

Row = dict[str, str]
PROTOCOLS: dict[str, dict[str, Callable[[Row], bool]]] = {
    "main": {
        "refs": lambda r: r["sequence"] in ("0006R0", "0016E5") and r["split"] in ("train", "val"),
        "dusk": lambda r: r["sequence"] == "0001TP",
        "day": lambda r: r["sequence"] == "Seq05VD",
    },
    "queries-0006R0": {
        "refs": lambda r: r["sequence"] in ("0016E5", "Seq05VD"),
        "dusk": lambda r: r["sequence"] == "0001TP",
        "day": lambda r: r["sequence"] == "0006R0",
    },
    "queries-0016E5": {
        "refs": lambda r: r["sequence"] in ("0006R0", "Seq05VD"),
        "dusk": lambda r: r["sequence"] == "0001TP",
        "day": lambda r: r["sequence"] == "0016E5" and r["split"] == "train",
    },
}


#: Where the Table I command keeps each run's summary.json and table.md (the runs TABLE.md or NOTES.md cite).
RESULTS = Path(__file__).resolve().parent / "results"


def _suffix(protocol: str) -> str:
    return "" if protocol == "main" else f"-{protocol}"


def data_dir(work: Path, protocol: str = "main") -> Path:
    """Where a protocol's folders are laid out under ``--work`` (``data``, ``data-<protocol>``)."""
    return work / f"data{_suffix(protocol)}"


def index_dir(work: Path, network: str, descriptor: str, protocol: str = "main", fusion: str | None = None) -> Path:
    """The index a protocol's references make for a network and descriptor (and fusion classes), under ``--work``."""
    classes = f"-{fusion.replace(',', '+')}" if fusion else ""
    return work / f"index-{network}-{descriptor}{classes}{_suffix(protocol)}"


def main(assets: Path, out: Path, protocol: str = "main", every: int = 1, every_ref: int = 1) -> None:
    """Lay out a protocol's folders; ``every``, ``every_ref`` > 1 keep every n-th query and reference frame (a
    small copy for smoke runs)."""
    camvid = assets / "camvid"
    with (camvid / "index.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    for group, keep in PROTOCOLS[protocol].items():
        img_dir, lab_dir = out / group, out / f"{group}_labels"
        img_dir.mkdir(parents=True, exist_ok=True)
        lab_dir.mkdir(parents=True, exist_ok=True)
        n = 0
        wanted = set()
        for r in [r for r in rows if keep(r)][:: every_ref if group == "refs" else every]:
            name = Path(r["image"]).name
            wanted.add(name)
            for src, dst in ((camvid / r["image"], img_dir / name), (camvid / r["label"], lab_dir / name)):
                if not dst.exists():
                    dst.symlink_to(src.resolve())
            n += 1
        # a folder laid out before with another --every keeps links this run did not ask for: they go, so
        # that the folder holds this protocol's frames and no others (what is evaluated is what is printed)
        stale = 0
        for folder in (img_dir, lab_dir):
            for link in folder.iterdir():
                if link.name not in wanted and link.is_symlink():
                    link.unlink()
                    stale += folder is img_dir
        note = f" ({stale} left from another selection removed)" if stale else ""
        print(f"{group}: {n} frames in {img_dir}{note}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("assets", type=Path, help="the asset folder (camvid/index.csv inside)")
    ap.add_argument("out", type=Path, help="where to lay out the protocol's folders")
    ap.add_argument("protocol", nargs="?", default="main", choices=sorted(PROTOCOLS))
    args = ap.parse_args()
    if not (args.assets / "camvid" / "index.csv").is_file():
        sys.exit(f"error: {args.assets / 'camvid' / 'index.csv'} not found: pass the asset folder (README, assets)")
    main(args.assets, args.out, args.protocol)

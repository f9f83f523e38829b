"""Lay out the evaluation protocol's folders (METHOD.md) as symlinks into the asset folder.

    refs/        day frames of 0006R0 and 0016E5 (train + val): 406 references
    refs_labels/ their labels
    dusk/ dusk_labels/   the 0001TP frames present (62, real dusk)
    day/  day_labels/    Seq05VD test (171, clean day; synthetic conditions are applied to these)

Usage: python benchmarks/accuracy/prepare.py ASSETS_DIR OUT_DIR
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

GROUPS = {
    "refs": lambda r: r["sequence"] in ("0006R0", "0016E5") and r["split"] in ("train", "val"),
    "dusk": lambda r: r["sequence"] == "0001TP",
    "day": lambda r: r["sequence"] == "Seq05VD",
}


def main(assets: Path, out: Path) -> None:
    camvid = assets / "camvid"
    with (camvid / "index.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    for group, keep in GROUPS.items():
        img_dir, lab_dir = out / group, out / f"{group}_labels"
        img_dir.mkdir(parents=True, exist_ok=True)
        lab_dir.mkdir(parents=True, exist_ok=True)
        n = 0
        for r in rows:
            if not keep(r):
                continue
            name = Path(r["image"]).name
            for src, dst in ((camvid / r["image"], img_dir / name), (camvid / r["label"], lab_dir / name)):
                if not dst.exists():
                    dst.symlink_to(src.resolve())
            n += 1
        print(f"{group}: {n} frames in {img_dir}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))

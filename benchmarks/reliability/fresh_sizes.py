"""`simplace segment --index` on frame sizes it has never run, one fresh export cache, N runs in a row: every
run must end with status 0 (not 134, the abort at exit while a background export ran) and print nothing but
progress and the product's own messages.

    python benchmarks/reliability/fresh_sizes.py --index INDEX --images DIR --weights-dir DIR [--runs 20]

Each run resizes 4 frames to a new size (aspects from 1.2:1 to 4:1, so that most sizes are new input shapes
of the network: its export then runs in the background during the run and must be waited for). Writes
fresh_sizes.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
PROGRESS = re.compile(r"^[\w ,.()'-]+: \d+/\d+ \w+ \(\d+\.\d %\)")


def foreign(stderr: str) -> list[str]:
    lines = [seg.strip() for line in stderr.splitlines() for seg in line.split("\r")]
    return [ln for ln in lines if ln and not PROGRESS.match(ln) and not ln.startswith("simplace: ")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--out", type=Path, default=HERE / "fresh_sizes.json")
    args = ap.parse_args()
    frames = sorted(p for p in args.images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:4]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "SIMPLACE_EXPORT_DIR": str(Path(tmp) / "exports")}
        if args.weights_dir:
            env["SIMPLACE_WEIGHTS_DIR"] = str(args.weights_dir)
        for i in range(args.runs):
            aspect = 1.2 + 2.8 * i / max(args.runs - 1, 1)
            h = 300 + 7 * i
            size = (round(h * aspect), h)
            folder = Path(tmp) / f"in{i}"
            folder.mkdir()
            for f in frames:
                Image.open(f).convert("RGB").resize(size).save(folder / f.name)
            t0 = time.perf_counter()
            command = [sys.executable, "-m", "app.cli", "segment", str(folder), "--index", str(args.index), "-o",
                       str(Path(tmp) / f"out{i}")]  # fmt: skip
            done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
            run = {"size": f"{size[0]}x{size[1]}", "status": done.returncode,
                   "seconds": round(time.perf_counter() - t0, 1),
                   "waited_for_an_export": "finishing the runtime's export" in done.stderr,
                   "foreign_lines": foreign(done.stderr)}  # fmt: skip
            runs.append(run)
            print(json.dumps(run), flush=True)
    summary = {"runs": len(runs), "status_0": sum(r["status"] == 0 for r in runs),
               "waited_for_an_export": sum(r["waited_for_an_export"] for r in runs),
               "with_foreign_lines": sum(bool(r["foreign_lines"]) for r in runs), "each": runs,
               "command": " ".join(sys.argv)}  # fmt: skip
    args.out.write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "each"}))


if __name__ == "__main__":
    main()

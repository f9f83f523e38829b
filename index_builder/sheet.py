"""``simplace index sheet``: one picture of the references a version added, to look at a batch before it serves.

The ingestion gate's tests are per frame at a family-wise level, so a few of the many frames a fleet proposes
under a condition pass them, and a query under that condition then retrieves exactly those (docs/INDEXES.md).
A night frame or a colour-cast one among a batch of daytime thumbnails is plain to the eye, so each version can
be looked at as a contact sheet: its added references' thumbnails (as the index keeps them) in rows, each with
its number in the sheet; the printed list maps the numbers to reference names, which ``index remove
--references`` takes (or ``index rollback`` undoes the whole batch).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from app.defaults import SHEET_COLUMNS, SHEET_MAX_FRAMES
from app.store.format import StoreError, current_version, is_versioned, version_dir
from app.store.reader import ReferenceIndex, version_thumbnails
from app.store.versions import version_changes, version_numbers

#: Pixels between thumbnails, and the height of the strip under each that carries its number.
GAP_PX = 4
LABEL_PX = 12
BACKGROUND = (255, 255, 255)
INK = (0, 0, 0)


def contact_sheet(thumbnails: NDArray[np.uint8], numbers: Sequence[int], columns: int = SHEET_COLUMNS) -> Image.Image:
    """(n, h, w, 3) thumbnails laid out ``columns`` to a row, each with ``numbers[i]`` written under it."""
    n = int(thumbnails.shape[0])
    if thumbnails.ndim != 4 or thumbnails.shape[3] != 3 or n == 0:
        raise StoreError(f"a sheet needs (n >= 1, h, w, 3) thumbnails, got shape {tuple(thumbnails.shape)}")
    if len(numbers) != n or columns < 1:
        raise StoreError(f"a sheet needs one number per thumbnail and columns >= 1 (got {len(numbers)}, {columns})")
    h, w = int(thumbnails.shape[1]), int(thumbnails.shape[2])
    cols = min(columns, n)
    rows = -(-n // cols)
    cell_w, cell_h = w + GAP_PX, h + LABEL_PX + GAP_PX
    sheet = Image.new("RGB", (cols * cell_w + GAP_PX, rows * cell_h + GAP_PX), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    for i in range(n):
        x, y = GAP_PX + (i % cols) * cell_w, GAP_PX + (i // cols) * cell_h
        sheet.paste(Image.fromarray(np.ascontiguousarray(thumbnails[i])), (x, y))
        draw.text((x, y + h), str(numbers[i]), fill=INK)
    return sheet


def added_ids(index: ReferenceIndex) -> list[int]:
    """The reference ids a version added to its parent, in row order (every reference for a build)."""
    changes = version_changes(index.path)
    if changes is None:  # a build, or a version from before changes were kept: all of it is new
        return list(range(len(index.references)))
    names = {r.name: i for i, r in enumerate(index.references)}
    return sorted(names[n] for n in changes.get("added", []) if n in names)


def version_sheet(root: Path, number: int | None = None, columns: int = SHEET_COLUMNS,
                  max_frames: int = SHEET_MAX_FRAMES, first: int = 1,
                  every: bool = False) -> tuple[Image.Image | None, list[tuple[int, str]], int]:  # fmt: skip
    """The sheet of version ``number`` (the current one by default) of a versioned index: the references it added
    (``every``: all it holds), from the ``first``-th (1-based) on, at most ``max_frames``. Returns the picture (None
    where the version added nothing), the (sheet number, reference name) pairs shown, and how many there are."""
    root = Path(root)
    if not is_versioned(root):
        raise StoreError(f"{root} is not a versioned index (build one with `simplace index build`)")
    number = current_version(root) if number is None else number
    if number not in version_numbers(root):
        have = ", ".join(map(str, version_numbers(root))) or "none"
        raise StoreError(f"{root} keeps no version {number}; it keeps: {have}")
    if max_frames < 1 or first < 1:
        raise StoreError(f"--max and --first must be at least 1, got {max_frames} and {first}")
    index = ReferenceIndex(version_dir(root, number), verify=False)  # its thumbnails are verified below
    thumbs = version_thumbnails(root, number)
    ids = list(range(len(index.references))) if every else added_ids(index)
    shown = list(enumerate(ids, start=1))[first - 1 : first - 1 + max_frames]
    named = [(k, index.references[i].name) for k, i in shown]
    if not shown:
        return None, named, len(ids)
    picture = contact_sheet(np.asarray(thumbs[[i for _, i in shown]]), [k for k, _ in shown], columns)
    return picture, named, len(ids)


# ----------------------------------------------------------------------------- CLI


#: What ``--out`` may name.
FORMATS = (".png", ".jpg", ".jpeg")


def main(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() not in FORMATS:
        raise StoreError(f"--out must name a {', '.join(FORMATS)} file, got {str(args.out)!r}")
    picture, named, total = version_sheet(args.index, args.version, args.columns, args.max, args.first, args.all)
    number = current_version(args.index) if args.version is None else args.version
    what = "references" if args.all else "references it added"
    if picture is None:
        print(f"{args.index}: version {number} has no {what} from number {args.first} on ({total} in all)")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.suffix.lower() in (".jpg", ".jpeg"):
        picture.save(args.out, "JPEG", quality=90)
    else:
        picture.save(args.out, "PNG")
    last = named[-1][0]
    print(f"{args.index}: version {number}, {what} {named[0][0]}-{last} of {total} -> {args.out}")
    for k, name in named:
        print(f"{k:>5}  {name}")
    if last < total:
        print(f"... {total - last} more: --first {last + 1}")
    return 0

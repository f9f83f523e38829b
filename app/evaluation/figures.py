"""PNG figures of an evaluation: the paper's Fig. 4b scatter and a grid of best and worst frames."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.engine import DEFAULT_METHOD, Engine
from app.evaluation.cameras import query_frame

GRID_EXAMPLES = 3


def scatter_figure(results: dict[str, Any], path: Path) -> None:
    """Base road IoU per frame (x) against the change each fusion method makes (y)."""
    frames = results["per_frame"]
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for m, colour in (("paper", "tab:orange"), (DEFAULT_METHOD, "tab:blue")):
        if m not in results["methods"]:
            continue
        pts = [(f["base"], f[m] - f["base"]) for f in frames if f["base"] is not None and f[m] is not None]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.scatter(
                x, y, s=12, alpha=0.7, c=colour, label=f"{m} (pooled {results['methods'][m]['delta_road_iou']:+.1f})"
            )
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("base road IoU per frame (%)")
    ax.set_ylabel("change in road IoU (points)")
    ax.set_title(f"{results['settings']['condition']}: {results['settings']['n_queries']} frames")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def example_grid(
    engine: Engine,
    results: dict[str, Any],
    pairs: list[tuple[Path, Path]],
    queries: Path,
    path: Path,
    condition: str,
    severity: int,
    seed: int,
    k: int,
    l: int,
    table: NDArray[np.int64],
    void: int | None,
    place_of: Callable[[Engine, str], str | None],
    camera: str = "none",
) -> None:
    """Rows: the best and worst frames by change; columns: query, base, template, fused, ground truth."""
    frames = results["per_frame"]
    scored = [
        (f[DEFAULT_METHOD] - f["base"], i)
        for i, f in enumerate(frames)
        if f.get(DEFAULT_METHOD) is not None and f["base"] is not None
    ]
    if not scored:
        return
    scored.sort()
    pick = [i for _, i in scored[-GRID_EXAMPLES:][::-1]] + [i for _, i in scored[:GRID_EXAMPLES]]
    pick = list(dict.fromkeys(pick))
    road = engine.road
    road_label = int(table[road])
    fig, axes = plt.subplots(len(pick), 5, figsize=(15, 2.6 * len(pick)), dpi=80, squeeze=False)
    for row, i in enumerate(pick):
        f, lab_path = pairs[i]
        name = f.relative_to(queries).as_posix()
        img, truth = query_frame(f, lab_path, name, camera, condition, severity, seed)
        a = engine.analyse(img, k, l, place=place_of(engine, name))
        base = engine.apply(a, "base")
        fused = engine.apply(a, DEFAULT_METHOD)
        panels = [
            (img, f"{Path(name).stem}"),
            (imaging.overlay(img, base.road_mask), f"base {frames[i]['base']:.1f}"),
            (
                imaging.overlay(img, t_road if (t_road := fused.template_road_mask()) is not None else base.road_mask),
                f"template (top-{k})",
            ),
            (imaging.overlay(img, fused.road_mask), f"{DEFAULT_METHOD} {frames[i][DEFAULT_METHOD]:.1f}"),
            (imaging.overlay(img, truth == road_label), "ground truth"),
        ]
        for col, (im, title) in enumerate(panels):
            ax = axes[row][col]
            ax.imshow(im)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

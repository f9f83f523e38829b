"""``--engine ray``: a local Ray instance builds the same index, byte for byte, as the local engine."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.store.format import Reference, StoreError, resolve_index
from app.store.writer import BuildPlan, IndexWriter, write_shard
from index_builder.build import build_index
from index_builder.grow import add_references
from tests.helpers import synthetic_torchscript, write_scenes

ARRAYS = ("logits", "coverage", "descriptors", "thumbnails", "sigma_ref", "mean_logits", "calibration")


def test_ray_engine_builds_the_local_engines_index(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="Ray is the optional extra simplace[ray] (installed by the dev extras)")
    refs = tmp_path / "refs"
    write_scenes(refs, 7, "placeA", 0)
    write_scenes(refs, 6, "placeB", 100)
    net = str(synthetic_torchscript(tmp_path / "net"))
    local = build_index(refs, tmp_path / "local", net, "thumbnail", batch_size=3, progress=False)
    ray_idx = build_index(refs, tmp_path / "ray", net, "thumbnail", batch_size=3, progress=False, engine="ray",
                          workers=2)  # fmt: skip
    local, ray_idx = resolve_index(local), resolve_index(ray_idx)
    for name in ARRAYS:
        a = np.load(local / f"{name}.npy", allow_pickle=False)
        b = np.load(ray_idx / f"{name}.npy", allow_pickle=False)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert (local / "references.json").read_text() == (ray_idx / "references.json").read_text()
    assert not (ray_idx / "shards").exists()  # merged and removed
    build = json.loads((ray_idx / "manifest.json").read_text())["build"]
    assert build["engine"] == "ray" and build["workers"] == 2
    # an add on Ray runs only the new images there, and writes the version a local add writes
    new = write_scenes(tmp_path / "new", 5, "placeC", 300)
    roots = [local.parent.parent, ray_idx.parent.parent]
    add_references(roots[0], new, batch_size=2, progress=False)
    add_references(roots[1], new, batch_size=2, progress=False, engine="ray", workers=2)
    grown = [resolve_index(r) for r in roots]
    assert [g.name for g in grown] == ["2", "2"]
    for name in (*ARRAYS, "calibration_rows", "calibration_neighbours"):
        a, b = (np.load(g / f"{name}.npy", allow_pickle=False) for g in grown)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), name
    version = json.loads((grown[1] / "manifest.json").read_text())
    assert version["build"]["engine"] == "ray" and version["build"]["images_last_run"] == 5
    assert version["version"]["added"] == 5 and not (grown[1] / "shards").exists()


def _plan(n: int) -> BuildPlan:
    return BuildPlan(
        references=[Reference(i, f"r{i}.png", "p", None, None) for i in range(n)],
        class_names=["road", "other"],
        road_class=0,
        void_class=None,
        store_resolution=(2, 3),
        descriptor_dim=4,
        gt_priors=False,
        thumbnail_size=None,
        settings={},
    )


def _rows(ids: np.ndarray) -> dict[str, np.ndarray]:
    k = ids.size
    return {
        "logits": np.full((k, 2, 2, 3), 1, np.float16) * ids[:, None, None, None],
        "coverage": np.tile([0.5, 0.5], (k, 1)).astype(np.float32),
        "descriptors": np.eye(4, dtype=np.float32)[ids % 4],
        "confidence": (0.5 + ids / 100).astype(np.float32),
    }


def test_shards_merge_in_id_order_and_must_cover_every_reference_once(tmp_path: Path) -> None:
    w = IndexWriter(tmp_path / "idx", _plan(5))
    w.open()
    write_shard(w.shard_dir, np.array([3, 4]), _rows(np.array([3, 4])))
    write_shard(w.shard_dir, np.array([0, 1]), _rows(np.array([0, 1])))
    with pytest.raises(StoreError, match="cover 4 of 5"):
        w.merge_shards(w.finished_shards())
    write_shard(w.shard_dir, np.array([2, 3]), _rows(np.array([2, 3])))
    with pytest.raises(StoreError, match="repeats rows"):
        w.merge_shards(w.finished_shards())
    (w.shard_dir / "shard-000000002-2" / "ids.npy").unlink()  # an unfinished shard does not count
    write_shard(w.shard_dir, np.array([2]), _rows(np.array([2])))
    w.merge_shards(w.finished_shards())
    assert w.done == 5
    assert w.read("logits")[:, 0, 0, 0].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(w.read("confidence"), 0.5 + np.arange(5) / 100, rtol=1e-6)
    assert not w.shard_dir.exists()

"""``simplace index build --engine ray``: the same batches as the local build, run by a Ray Data actor pool.

Each network batch of the local build (``batch_size`` consecutive references) is one row of a Ray dataset;
``map_batches`` hands ``chunks_per_shard`` of them to an actor that loads the network once, runs each chunk
exactly as the local engine does (so the rows are bit-identical), and writes them as one shard through the
store. The driver only tracks finished shards; the store merges them into the index, and the set-wide
statistics are derived from the merged rows as in a local build. Finished shards survive an interruption,
so running the same command again resumes.

Workers must see the images, the weights folder and the index's ``.partial`` folder at the same paths
(one machine, or a shared file system on a cluster). Ray is an optional extra: ``pip install simplace[ray]``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.errors import UserError
from app.models.descriptors import get_descriptor
from app.models.registry import get_segmenter
from app.progress import Progress
from app.store.writer import BuildPlan, IndexWriter, read_shard, write_shard
from index_builder.rows import process_batch  # the very function the local engine runs

#: Network batches per shard (each shard is one ``map_batches`` batch and one folder on disk).
DEFAULT_CHUNKS_PER_SHARD = 16


class DistributedBuildError(UserError):
    code = "build_error"


def _ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise DistributedBuildError(
            "--engine ray needs Ray Data: pip install 'simplace[ray]' (or use the default --engine local)"
        ) from e
    return ray


class _ShardWorker:
    """A Ray actor: the network loaded once, then whole shards of network batches written through the store."""

    def __init__(self, segmenter: str, descriptor: str, weights_dir: str | None, threads: int | None,
                 plan: BuildPlan, shard_dir: str) -> None:  # fmt: skip
        short_side = plan.settings.get("input_short_side")  # the working scale the local loop runs at
        self.seg = get_segmenter(segmenter, Path(weights_dir) if weights_dir else None, threads, short_side)
        self.desc = get_descriptor(descriptor, self.seg)
        self.plan = plan
        self.shard_dir = Path(shard_dir)

    def __call__(self, batch: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
        ids_all: list[NDArray[np.int64]] = []
        rows_all: dict[str, list[NDArray[Any]]] = {}
        for start, paths in zip(batch["start"], batch["paths"], strict=True):
            files = str(paths).split("\n")
            rows = process_batch([imaging.decode(Path(f)) for f in files], self.seg, self.desc, self.plan)
            ids_all.append(np.arange(int(start), int(start) + len(files), dtype=np.int64))
            for name, values in rows.items():
                rows_all.setdefault(name, []).append(values)
        ids = np.concatenate(ids_all)
        shard = write_shard(self.shard_dir, ids, {k: np.concatenate(v) for k, v in rows_all.items()})
        return {"shard": np.array([str(shard)]), "rows": np.array([ids.size])}


def run_ray(
    writer: IndexWriter,
    plan: BuildPlan,
    paths: list[Path],
    segmenter: str,
    descriptor: str,
    weights_dir: Path | None,
    threads: int | None,
    batch_size: int,
    workers: int,
    address: str | None = None,
    chunks_per_shard: int = DEFAULT_CHUNKS_PER_SHARD,
    progress: bool = True,
    first: int = 0,
) -> None:
    """Write the rows ``first + j`` of ``paths[j]`` with a Ray actor pool, then merge the shards into ``writer``
    (rows before ``first`` are already in it: an add's copied references)."""
    if workers < 1:
        raise DistributedBuildError("--workers must be at least 1")
    ray = _ray()
    n = len(paths)
    if writer.done >= first + n:
        return
    done_ids = np.zeros(n, dtype=bool)
    shards = writer.finished_shards()
    for shard in shards:
        ids, _ = read_shard(shard, [])
        done_ids[ids - first] = True
    chunks = [
        {"start": first + s, "paths": "\n".join(str(p) for p in paths[s : s + batch_size])}
        for s in range(0, n, batch_size)
        if not done_ids[s : s + batch_size].all()
    ]
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, num_cpus=None if address else workers * (threads or 1), include_dashboard=False,
                 log_to_driver=False, configure_logging=False)  # fmt: skip
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        ctx.execution_options.preserve_order = False
        per_shard = max(1, min(chunks_per_shard, math.ceil(len(chunks) / workers)))  # small builds use every worker
        ds = ray.data.from_items(chunks, override_num_blocks=math.ceil(len(chunks) / per_shard))
        out = ds.map_batches(
            _ShardWorker,
            fn_constructor_kwargs={
                "segmenter": segmenter,
                "descriptor": descriptor,
                "weights_dir": str(weights_dir) if weights_dir else None,
                "threads": threads,
                "plan": plan,
                "shard_dir": str(writer.shard_dir),
            },
            batch_size=per_shard,
            compute=ray.data.ActorPoolStrategy(size=workers),
            num_cpus=threads or 1,
            batch_format="numpy",
        )
        with Progress(n, f"indexing (ray, {workers} workers)", initial=int(done_ids.sum()), enabled=progress) as bar:
            for b in out.iter_batches(batch_size=1, batch_format="numpy"):
                bar.update(int(b["rows"].sum()))
    finally:
        if started_here:
            ray.shutdown()
    writer.merge_shards(writer.finished_shards(), first)

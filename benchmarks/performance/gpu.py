"""The product on one device: the bare network, the priors against it, and the service with and without batching.

    python benchmarks/performance/gpu.py --images QUERIES --weights-dir W --index INDEX [--device cuda] [--n 16]

``--images``: query frames the index does not hold. A query that is one of the references ties its own stored
confidence in the confidence test, and the two backends' float32 means differ in the last bit (torch's exp and
reduction order are not NumPy's), so such a tie may fall either way and the answers with it.

Run by ``gpu.sh`` on a GPU machine (``--device cpu`` for a dry run anywhere). In one process, one device:

1. **The bare network**, each built-in one, eager PyTorch: ms per frame at batch 1 and images/s at batch
   ``--batch`` (the throughput a dynamic batcher in front of the bare network would reach), in fp32 and,
   on CUDA (or with ``--precisions fp32,fp16``), fp16, with the share of labels fp16 changes against fp32;
   then the default's answers in fp16 against fp32 through the engine (labels changed, frames decided
   otherwise), by day and at night.
2. **The priors against the forward**, through the engine on ``--index``: per frame, the forward's
   milliseconds and the rest of a ``prior+query`` answer's (descriptor, search, template, fusion), from
   the engine's own stage timings, by day and at night (where the fusion runs), with the per-pixel passes
   in NumPy on the host and in torch on the device (``SIMPLACE_PRIORS_BACKEND``), taking turns, their
   answers checked equal. The target: the priors at most 10 % of the forward with ``auto``'s backend.
3. **The service**, by ``throughput.py`` on this device: requests/s and p50/p99 at 1, 2, 4 and 8 clients,
   without batching and with ``--batch``, one worker computing up to ``--batch`` requests at once.

Prints a summary and writes gpu.json beside this file (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from app import imaging  # noqa: E402
from app.core.methods import DEFAULT_METHOD  # noqa: E402
from app.engine import Engine  # noqa: E402
from app.evaluation.conditions import apply_condition  # noqa: E402
from app.execution import PRECISIONS, Precision  # noqa: E402
from app.models.registry import get_segmenter  # noqa: E402
from app.models.runtime import Execution, resolve_device, resolve_priors  # noqa: E402
from benchmarks.accuracy.compare_runs import stepped  # noqa: E402

NETWORKS = ("espnetv2-s2.0-cityscapes", "espnet-camvid", "espnet-cityscapes")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bare_network(name: str, frames: list[np.ndarray], weights: Path | None, device: str, batch: int,
                 precisions: tuple[Precision, ...]) -> dict[str, Any]:  # fmt: skip
    out: dict[str, Any] = {}
    labels: dict[str, list[np.ndarray]] = {}
    for prec in precisions:
        seg = get_segmenter(name, weights, threads=1, execution=Execution(device, "eager", prec))
        xs = [seg.preprocessing.to_tensor([f]) for f in frames]
        xb = torch.cat([xs[i % len(xs)] for i in range(batch)])
        with torch.inference_mode():
            for _ in range(3):  # warm-up: cuDNN's algorithm search, the allocator
                seg.forward_fn(xs[0])
                seg.forward_fn(xb)
            single = []
            labels[prec] = []
            for x in xs:
                t0 = time.perf_counter()
                logits = seg.forward_fn(x)[0].cpu()  # the logits handed back to the host: a sync
                single.append(time.perf_counter() - t0)
                labels[prec].append(logits.argmax(1).numpy())
            batched = []
            for _ in range(max(3, len(xs) // batch)):
                t0 = time.perf_counter()
                seg.forward_fn(xb)[0].cpu()
                batched.append(time.perf_counter() - t0)
        out[prec] = {
            "batch1_ms_p50": round(1e3 * statistics.median(single), 2),
            "batch1_images_per_s": round(1 / statistics.median(single), 1),
            f"batch{batch}_images_per_s": round(batch / statistics.median(batched), 1),
            "input": f"{xs[0].shape[2]}x{xs[0].shape[3]}",
        }
    if "fp16" in labels:
        diff = [float((a != b).mean()) for a, b in zip(labels["fp16"], labels["fp32"], strict=True)]
        out["fp16"]["labels_differing_vs_fp32"] = float(np.mean(diff))
    return out


#: The conditions the priors and half precision are measured in: clean, and night (where the fusion runs).
CONDITIONS = ("none", "night")


def conditioned(frames: list[np.ndarray]) -> dict[str, list[np.ndarray]]:
    """The frames as each of ``CONDITIONS`` shows them (night rendered once, for every measurement)."""
    return {c: frames if c == "none" else [apply_condition(f, c, 4, seed=1) for f in frames] for c in CONDITIONS}


def priors(index: Path, seen_in: dict[str, list[np.ndarray]], weights: Path | None,
           device: str) -> dict[str, Any]:  # fmt: skip
    """The priors against the forward, with their per-pixel passes in NumPy on the host and in torch on the
    network's device (``SIMPLACE_PRIORS_BACKEND``), the two taking turns frame by frame, by day and at night
    (where the fusion runs); each frame's two answers must be equal."""
    engines = {b: Engine.from_index(index, weights, threads=1, verify=False,
                                    execution=Execution(device, "eager", priors=b))  # type: ignore[arg-type]
               for b in ("numpy", "torch")}  # fmt: skip
    for e in engines.values():
        e.prepare()
    out: dict[str, Any] = {"auto": resolve_priors("auto", resolve_device(device))}
    for condition, seen in seen_in.items():
        rows: dict[str, list[dict[str, float]]] = {b: [] for b in engines}
        fused = 0
        for i, f in enumerate([seen[0], *seen]):
            answers, confidence = {}, {}
            for b, engine in engines.items():
                a = engine.analyse(f)
                t0 = time.perf_counter()
                answers[b] = engine.apply(a, "prior+query")
                answer_ms = (time.perf_counter() - t0) * 1e3
                confidence[b] = engine.query_confidence(a)  # after the clock: the answer's own pass is timed
                t = dict(a.timings_ms)
                rest = t.get("descriptor", 0.0) + t.get("search", 0.0) + answer_ms
                if i:  # the first frame warms up
                    rows[b].append({"forward_ms": t["forward"], "priors_ms": rest, "total_ms": t["forward"] + rest,
                                    "share": rest / t["forward"]})  # fmt: skip
            if not np.array_equal(answers["numpy"].labels, answers["torch"].labels):
                said = {b: {"confidence": confidence[b], **answers[b].extra} for b in engines}
                raise SystemExit(f"the two backends disagree on frame {i} ({condition}): {json.dumps(said)}")
            fused += i > 0 and answers["numpy"].extra["prior_weight"] > 0
        medians = {b: {k: round(statistics.median(r[k] for r in rs), 3) for k in rs[0]} for b, rs in rows.items()}
        out[condition] = {"frames": len(seen), "fused": int(fused), "answers_equal": True, **medians}
    chosen = out["auto"]
    out["target_share"] = 0.10
    out["met"] = all(out[c][chosen]["share"] <= 0.10 for c in CONDITIONS)
    return out


def half_precision(index: Path, seen_in: dict[str, list[np.ndarray]], weights: Path | None,
                   device: str) -> dict[str, Any]:  # fmt: skip
    """The default's answers with the network in fp16 against fp32 on the same frames, by day and at night:
    the share of labels that differ, and the frames whose decision differs (the prior used where it was not,
    or another eighth of weight: ``compare_runs.stepped``), as TABLE.md's "Half precision" counts them."""
    engines = {p: Engine.from_index(index, weights, threads=1, verify=False, execution=Execution(device, "eager", p))
               for p in PRECISIONS}  # fmt: skip
    out: dict[str, Any] = {}
    for condition, seen in seen_in.items():
        differing, decided = [], 0
        for f in seen:
            answers = {p: e.apply(e.analyse(f), DEFAULT_METHOD) for p, e in engines.items()}
            full, half = answers["fp32"], answers["fp16"]
            differing.append(float((full.labels != half.labels).mean()))
            decided += stepped(full.extra.get("prior_weight"), half.extra.get("prior_weight"))
        out[condition] = {"frames": len(seen), "labels_differing": float(np.mean(differing)),
                          "decided_otherwise": int(decided)}  # fmt: skip
    return out


def service(index: Path, images: Path, weights: Path | None, device: str, batch: int, seconds: float) -> dict[str, Any]:
    out = HERE / f"_throughput_{os.getpid()}.json"
    cmd = [sys.executable, str(HERE / "throughput.py"), "--index", str(index), "--images", str(images),
           "--seconds", str(seconds), "--runtimes", "eager", "--batching", f"1,{batch}",
           "--layouts", f"1x{batch}", "--clients", "1,2,4,8", "--out", str(out)]  # fmt: skip
    if weights:
        cmd += ["--weights-dir", str(weights)]
    subprocess.run(cmd, check=True, cwd=REPO, env={**os.environ, "SIMPLACE_DEVICE": device})
    try:
        return dict(json.loads(out.read_text()))
    finally:
        out.unlink(missing_ok=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--index", type=Path, required=True, help="an index of one of the built-in networks")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--n", type=int, default=16, help="frames per measurement")
    ap.add_argument("--batch", type=int, default=8, help="the batch size compared with batch 1")
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds per service measurement")
    ap.add_argument(
        "--precisions",
        default=None,
        help="comma-separated (default: fp32,fp16 on CUDA, fp32 elsewhere; fp16 on a CPU runs slowly)",
    )
    ap.add_argument("--skip-service", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE / "gpu.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dev = resolve_device(args.device)
    frames = [imaging.decode(f) for f in imaging.list_images(args.images)[: args.n]]
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU (dry run)"
    result: dict[str, Any] = {"command": " ".join(sys.argv), "device": str(dev), "card": card,
                              "torch": torch.__version__, "frames": len(frames), "networks": {}}  # fmt: skip
    asked = args.precisions.split(",") if args.precisions else PRECISIONS if dev.type == "cuda" else ("fp32",)
    if not set(asked) <= set(PRECISIONS):
        raise SystemExit(f"error: --precisions takes {', '.join(PRECISIONS)}")
    precisions = tuple(p for p in PRECISIONS if p in asked)
    for name in args.networks.split(","):
        result["networks"][name] = r = bare_network(name, frames, args.weights_dir, args.device, args.batch, precisions)
        print(name, json.dumps(r), flush=True)
    seen_in = conditioned(frames)
    if "fp16" in precisions:
        result["half_precision"] = half_precision(args.index, seen_in, args.weights_dir, args.device)
        print("half precision", json.dumps(result["half_precision"]), flush=True)
    result["priors"] = priors(args.index, seen_in, args.weights_dir, args.device)
    print("priors", json.dumps(result["priors"]), flush=True)
    if not args.skip_service:
        result["service"] = service(args.index, args.images, args.weights_dir, args.device, args.batch, args.seconds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out} ({card})")


if __name__ == "__main__":
    main()

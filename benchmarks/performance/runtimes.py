"""The built-in networks' forward under each runtime, side by side on the same frames, one thread.

    python benchmarks/performance/runtimes.py --images DIR --weights-dir ../shared/assets/weights [--n 16]

For each network: eager PyTorch (the reference), OpenVINO and ONNX Runtime on the product's export
(``app.models.runtime``), the same export with int8 dynamic quantisation
(``onnxruntime.quantization.quantize_dynamic``), ``torch.compile`` (inductor) and eager PyTorch in fp16
(``SIMPLACE_PRECISION=fp16``: on the CPU, PyTorch's half kernels). The runtimes take turns
frame by frame, so drift on a shared machine hits them alike; each frame's logits are compared with eager's
(largest difference, share of labels that differ). Prints a table and writes runtimes.json beside this file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from app import imaging  # noqa: E402
from app.models.registry import get_segmenter  # noqa: E402
from app.models.runtime import Execution, OnnxForward  # noqa: E402

NETWORKS = ("espnetv2-s2.0-cityscapes", "espnet-camvid", "espnet-cityscapes")


def _quantised(fwd: OnnxForward, shape: tuple[int, int], work: Path) -> Callable[[torch.Tensor], Any]:
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre, q = work / "pre.onnx", work / "int8.onnx"
    quant_pre_process(str(fwd.path_for(shape)), str(pre))
    quantize_dynamic(str(pre), str(q), weight_type=QuantType.QUInt8)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(q), opts, providers=["CPUExecutionProvider"])
    return lambda x: torch.from_numpy(sess.run(None, {"x": x.numpy()})[0])


def network(name: str, frames: list[np.ndarray], weights: Path | None, work: Path, compile_: bool) -> dict[str, Any]:
    eager = get_segmenter(name, weights, threads=1)
    onnx = get_segmenter(name, weights, threads=1, execution=Execution(runtime="onnx", export_dir=work / "exports"))
    pre = eager.preprocessing
    xs = [pre.to_tensor([f]) for f in frames]
    shape = (int(xs[0].shape[2]), int(xs[0].shape[3]))
    t0 = time.perf_counter()
    assert onnx.prepare(*frames[0].shape[:2]), "the export failed"
    export_s = time.perf_counter() - t0
    assert isinstance(onnx.forward_fn, OnnxForward)
    vino = get_segmenter(name, weights, threads=1, execution=Execution(runtime="openvino", export_dir=work / "exports"))
    assert vino.prepare(*frames[0].shape[:2]), "OpenVINO could not run the export"  # the same file: no export
    half = get_segmenter(name, weights, threads=1, execution=Execution("cpu", "eager", "fp16"))
    runs: dict[str, Callable[[torch.Tensor], Any]] = {
        "eager": lambda x: eager.forward_fn(x)[0],
        "openvino": lambda x: vino.forward_fn(x)[0],
        "onnx": lambda x: onnx.forward_fn(x)[0],
        "eager-fp16": lambda x: half.forward_fn(x)[0],
    }
    notes: dict[str, Any] = {"export_s": round(export_s, 1), "input": f"{shape[0]}x{shape[1]}"}
    try:
        runs["onnx-int8-dynamic"] = _quantised(onnx.forward_fn, shape, work)
    except Exception as e:  # recorded, not hidden
        notes["onnx-int8-dynamic"] = f"failed: {str(e)[:200]}"
    if compile_:
        module = onnx.forward_fn.module
        try:
            compiled = torch.compile(module.forward_with_features)
            t0 = time.perf_counter()
            with torch.inference_mode():
                compiled(xs[0])
            notes["compile_s"] = round(time.perf_counter() - t0, 1)
            runs["torch.compile"] = lambda x: compiled(x)[0]
        except Exception as e:
            notes["torch.compile"] = f"failed: {str(e)[:200]}"
    times: dict[str, list[float]] = {k: [] for k in runs}
    diffs: dict[str, list[float]] = {k: [] for k in runs}
    flips: dict[str, list[float]] = {k: [] for k in runs}
    with torch.inference_mode():
        for x in [xs[0], *xs]:  # the first frame once more, unmeasured, to warm every runtime
            ref = None
            for k, run in runs.items():
                t0 = time.perf_counter()
                out = run(x).float()
                dt = time.perf_counter() - t0
                if ref is None:
                    ref = out
                times[k].append(dt)
                diffs[k].append(float((out - ref).abs().max()))
                flips[k].append(float((out.argmax(1) != ref.argmax(1)).float().mean()))
    base = float(np.median(times["eager"][1:]))
    res = {}
    for k in runs:
        p50 = float(np.median(times[k][1:]))
        res[k] = {"p50_ms": round(p50 * 1e3, 1), "vs_eager": round(p50 / base, 3),
                  "max_logit_diff": float(np.max(diffs[k][1:])),
                  "labels_differing": float(np.mean(flips[k][1:]))}  # fmt: skip
    return {"runtimes": res, **notes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, required=True, help="a folder of frames (e.g. CamVid's Seq05VD test frames)")
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--n", type=int, default=16, help="frames measured per network")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile (it compiles for minutes)")
    ap.add_argument("--out", type=Path, default=HERE / "runtimes.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    frames = [imaging.decode(f) for f in imaging.list_images(args.images)[: args.n]]
    result: dict[str, Any] = {"command": " ".join(sys.argv), "threads": 1, "frames": len(frames),
                              "torch": torch.__version__, "networks": {}}  # fmt: skip
    import onnxruntime
    import openvino

    result["onnxruntime"] = onnxruntime.__version__
    result["openvino"] = openvino.get_version()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.networks.split(","):
            work = Path(tmp) / name
            work.mkdir()
            r = network(name, frames, args.weights_dir, work, not args.no_compile)
            result["networks"][name] = r
            print(name, json.dumps(r), flush=True)
    print("\n| network | runtime | p50 ms | x eager | largest logit diff | labels differing |")
    print("|---|---|---|---|---|---|")
    for name, r in result["networks"].items():
        for k, v in r["runtimes"].items():
            print(f"| {name} | {k} | {v['p50_ms']} | {v['vs_eager']:.2f} | {v['max_logit_diff']:.1e} | "
                  f"{100 * v['labels_differing']:.3f} % |")  # fmt: skip
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

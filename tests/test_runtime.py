"""Where and how a network runs: devices, the ONNX Runtime export cache, and the eager fallback."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from app.main import execution_of, serve
from app.models import runtime
from app.models.runtime import (
    EagerForward,
    Execution,
    ExportedForward,
    OnnxForward,
    OpenVinoForward,
    resolve_device,
    resolve_runtime,
)
from app.models.segmenter import ModelError
from app.settings import Settings

SHA = "ab" * 32


class Tiny(nn.Module):
    """A network of the built-in ones' shape: logits at the input's size and encoder features at 1/2."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.enc = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.PReLU(8))
        self.head = nn.Conv2d(8, 4, 1)

    def forward_with_features(self, x: Tensor) -> tuple[Tensor, Tensor]:
        f = self.enc(x)
        logits = nn.functional.interpolate(self.head(f), size=x.shape[2:], mode="bilinear", align_corners=False)
        return logits, f


#: Both runtimes that run the ONNX export: the cache, the check and the eager fallback are theirs alike.
EXPORTED = pytest.mark.parametrize("kind", [OnnxForward, OpenVinoForward], ids=["onnxruntime", "openvino"])


def _x(h: int, w: int, seed: int = 1) -> Tensor:
    return torch.from_numpy(np.random.default_rng(seed).standard_normal((1, 3, h, w)).astype(np.float32))


@EXPORTED
def test_an_export_gives_the_eager_networks_outputs_and_is_cached_by_weights_and_shape(
    kind: type[ExportedForward], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fwd = kind(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path)
    assert fwd.prepare((32, 48))
    path = tmp_path / f"tiny-{SHA[:16]}-32x48-b1-v{runtime.EXPORT_FORMAT}.onnx"
    assert path.is_file() and list(tmp_path.iterdir()) == [path]  # no partial file left beside it
    x = _x(32, 48)
    with torch.inference_mode():
        want, want_f = EagerForward(Tiny(), torch.device("cpu"))(x)
    got, got_f = fwd(x)
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5)
    assert got_f is not None and want_f is not None
    np.testing.assert_allclose(got_f.numpy(), want_f.numpy(), atol=1e-5)
    two = torch.cat([x, _x(32, 48, seed=2)])  # a batch runs image by image through the batch-1 export
    assert fwd(two)[0].shape == (2, 4, 32, 48)
    np.testing.assert_allclose(fwd(two)[0][:1].numpy(), got.numpy(), atol=1e-6)

    def no_export(*a: object, **k: object) -> None:
        raise AssertionError("exported again")

    monkeypatch.setattr(torch.onnx, "export", no_export)
    again = kind(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path)
    assert again.prepare((32, 48))  # read from the cache: no export
    other = kind(Tiny(), "tiny", "cd" * 32, threads=1, export_dir=tmp_path)
    assert not other.prepare((32, 48))  # other weights are another key: an export, which fails here
    assert torch.equal(other(x)[0], want)  # and the shape runs eagerly, exactly


@EXPORTED
def test_a_damaged_or_stale_export_is_made_again(kind: type[ExportedForward], tmp_path: Path) -> None:
    assert kind(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path).prepare((16, 16))
    path = next(tmp_path.iterdir())
    path.write_bytes(path.read_bytes()[:1000])  # truncated
    fwd = kind(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path)
    assert fwd.prepare((16, 16))
    x = _x(16, 16)
    np.testing.assert_allclose(fwd(x)[0].numpy(), fwd.eager(x)[0].numpy(), atol=1e-5)
    # an export from other weights under the same key (a weights file replaced without its hash changing)
    # fails the check against the network it is loaded for, and is made again from that network
    stale = kind(Tiny(seed=7), "tiny", SHA, threads=1, export_dir=tmp_path)
    assert stale.prepare((16, 16))
    np.testing.assert_allclose(stale(x)[0].numpy(), stale.eager(x)[0].numpy(), atol=1e-5)
    assert not np.allclose(stale(x)[0].numpy(), fwd(x)[0].numpy(), atol=1e-3)


def test_a_new_shape_runs_eagerly_and_is_exported_in_the_background_once_it_recurs(tmp_path: Path) -> None:
    fwd = OnnxForward(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path)
    x = _x(24, 40)
    with torch.inference_mode():
        for i in range(runtime.EXPORT_AFTER):
            first, _ = fwd(x)
            assert torch.equal(first, fwd.eager(x)[0])  # answered at once, eagerly
            if i < runtime.EXPORT_AFTER - 1:  # a one-off size (a probe) is not worth an export
                time.sleep(0.2)
                assert not fwd._pending and not list(tmp_path.iterdir())
    deadline = time.monotonic() + 120
    while (24, 40) not in fwd._sessions and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (24, 40) in fwd._sessions, "the background export did not finish in 120 s"
    assert "24x40" in fwd.describe()
    np.testing.assert_allclose(fwd(x)[0].numpy(), first.numpy(), atol=1e-5)


def test_devices_and_runtimes_that_cannot_run_here_are_refused_with_what_to_use(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cpu = torch.device("cpu")
    assert resolve_device("cpu") == cpu and resolve_device(" CPU ") == cpu
    assert resolve_runtime("auto", cpu, "fp32") == "openvino"  # measured the fastest on the CPU, same labels
    assert resolve_runtime("eager", cpu, "fp32") == "eager"
    assert resolve_runtime("auto", torch.device("cuda"), "fp32") == "eager"
    # fp16 runs eagerly wherever it is asked for (on the CPU slowly, to measure its effect); the exported
    # graphs and inductor's kernels are fp32, so naming them with fp16 is refused rather than ignored
    assert resolve_runtime("auto", cpu, "fp16") == "eager" == resolve_runtime("eager", cpu, "fp16")
    for name in ("openvino", "onnx", "compile"):
        with pytest.raises(ModelError, match=f"^precision fp16 runs with runtime eager \\(or auto\\), not {name}$"):
            resolve_runtime(name, cpu, "fp16")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="unknown device 'tpu:0'"):
        resolve_device("tpu:0")
    for name in ("onnx", "openvino"):
        with pytest.raises(ModelError, match=f"^runtime {name} runs on the CPU here; on a GPU use runtime eager"):
            resolve_runtime(name, torch.device("cuda"), "fp32")
    with pytest.raises(ModelError, match=r"^unknown runtime 'tensorrt'; use auto, eager, openvino, onnx or compile$"):
        resolve_runtime("tensorrt", cpu, "fp32")  # type: ignore[arg-type]
    # a machine without OpenVINO: auto falls back to ONNX Runtime, and naming OpenVINO says what to install
    real = runtime._importable
    monkeypatch.setattr(runtime, "_importable", lambda *m: "openvino" not in m and real(*m))
    assert resolve_runtime("auto", cpu, "fp32") == "onnx"
    with pytest.raises(
        ModelError, match=r"^runtime openvino needs openvino and onnxscript: pip install openvino onnxscript$"
    ):
        resolve_runtime("openvino", cpu, "fp32")
    monkeypatch.setattr(runtime, "_importable", lambda *m: False)
    assert resolve_runtime("auto", cpu, "fp32") == "eager"
    monkeypatch.setattr(runtime, "_importable", real)
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: the no-GPU errors cannot be shown here")
    assert resolve_device("auto") == cpu
    for spec in ("cuda", "cuda:1"):
        with pytest.raises(ModelError, match="no usable CUDA GPU; use auto or cpu"):
            resolve_device(spec)
    # the service refuses to start, saying why, before it loads anything
    monkeypatch.setenv("SIMPLACE_AUTH", "off")
    monkeypatch.setenv("SIMPLACE_DEVICE", "cuda")
    assert serve(argparse.Namespace(index=None, host=None, port=None, workers=None)) == 2
    assert "SIMPLACE_DEVICE / SIMPLACE_RUNTIME / SIMPLACE_PRECISION: device 'cuda'" in capsys.readouterr().err
    ex = execution_of(Settings(auth="off", device="auto", max_concurrency=3))
    assert (ex.device, ex.runtime, ex.precision, ex.concurrency) == ("auto", "auto", "fp32", 3)
    assert execution_of(Settings(auth="off", device="cpu", precision="fp16")).precision == "fp16"  # serves, slowly
    with pytest.raises(ModelError, match=r"^precision fp16 runs with runtime eager \(or auto\), not openvino$"):
        execution_of(Settings(auth="off", device="cpu", runtime="openvino", precision="fp16"))  # before any load
    args = type("Args", (), {"device": "cpu", "runtime": "eager", "precision": "fp32"})
    assert Execution.of(args) == Execution("cpu", "eager")


def test_fp16_on_the_cpu_runs_the_network_in_half_precision_and_answers_in_float32(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from app.models.runtime import make_forward

    with caplog.at_level("WARNING", logger="simplace.runtime"):
        fwd, name, prepare = make_forward(Tiny(), "tiny", SHA, 1, Execution("cpu", "auto", "fp16"))
    assert isinstance(fwd, EagerForward) and prepare is None and name == "eager"
    assert fwd.describe().endswith("on cpu, fp16")
    assert caplog.text.count("several times slower than fp32") == 1  # said once, when the forward is made
    assert next(fwd.module.parameters()).dtype == torch.float16
    x = _x(32, 48)
    half, feats = fwd(x)
    assert half.dtype == torch.float32 and feats is not None and feats.dtype == torch.float32
    full = EagerForward(Tiny(), torch.device("cpu"))(x)[0]
    assert not torch.equal(half, full)  # really computed in half precision ...
    np.testing.assert_allclose(half.numpy(), full.numpy(), atol=2e-2)  # ... to half precision's resolution


def test_the_compiled_runtime_runs_prepared_shapes_compiled_and_others_eagerly_from_two_threads() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from app.models.runtime import CompiledForward

    fwd = CompiledForward(Tiny(), torch.device("cpu"))
    x, other = _x(32, 48), _x(16, 24)
    assert "none yet" in fwd.describe()
    assert torch.equal(fwd(x)[0], fwd.eager(x)[0])  # not prepared: eager, exactly
    assert fwd.prepare((32, 48)) and "32x48" in fwd.describe()
    want = fwd.eager(x)[0]
    # the service computes two requests at once: both threads take the compiled code and agree with eager
    with ThreadPoolExecutor(2) as pool:
        outs = list(pool.map(lambda _: fwd(x), range(8)))
    for logits, feats in outs:
        np.testing.assert_allclose(logits.numpy(), want.numpy(), atol=1e-4)
        assert feats is not None and feats.shape == (1, 8, 16, 24)
    assert torch.equal(fwd(other)[0], fwd.eager(other)[0])  # another shape is never compiled by a request
    assert fwd(torch.cat([x, x]))[0].shape == (2, 4, 32, 48)


def test_openvino_runs_as_many_requests_at_once_as_the_service_computes_each_equal_to_eager(tmp_path: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    fwd = OpenVinoForward(Tiny(), "tiny", SHA, threads=1, export_dir=tmp_path, concurrency=2)
    assert "none yet" in fwd.describe()
    xs = [_x(32, 48, seed=s) for s in range(8)]
    assert torch.equal(fwd(xs[0])[0], fwd.eager(xs[0])[0])  # not prepared: eager, exactly
    assert fwd.prepare((32, 48)) and fwd.describe().startswith("OpenVINO ") and "32x48" in fwd.describe()
    with torch.inference_mode():
        want = [fwd.eager(x) for x in xs]
    with ThreadPoolExecutor(2) as pool:  # two callers at once, each with its own infer request
        outs = list(pool.map(fwd, xs * 4))
    for (logits, feats), (w_logits, w_feats) in zip(outs, want * 4, strict=True):
        np.testing.assert_allclose(logits.numpy(), w_logits.numpy(), atol=1e-5)
        assert feats is not None and w_feats is not None
        np.testing.assert_allclose(feats.numpy(), w_feats.numpy(), atol=1e-5)

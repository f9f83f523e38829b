"""Where and how a built-in network runs: its device, its precision and its runtime.

Four runtimes run the same weights:

- ``eager`` PyTorch, the reference every accuracy table was measured with;
- ``openvino``: OpenVINO on the network exported from those weights to ONNX (``torch.onnx.export(dynamo=True)``;
  the TorchScript exporter fails on ESPNetv2's adaptive pooling), on the CPU (``OpenVinoForward``);
- ``onnx``: ONNX Runtime on the same export, on the CPU (``OnnxForward``);
- ``compile``: ``torch.compile`` (inductor) for each prepared input shape (``CompiledForward``).

On this project's 2-core machine OpenVINO runs the built-in networks' forward in 0.56-0.67x the eager time on
one thread, ONNX Runtime in 0.76-0.91x, both with the same labels (benchmarks/performance/runtimes.py;
TABLE.md, "Runtimes"): ``auto`` picks OpenVINO on the CPU (ONNX Runtime where OpenVINO is not installed),
and eager PyTorch on a GPU.

An export is made for one input shape (a dynamic-shape export, tried, took minutes and failed on other
shapes at run time) and cached on disk, keyed by the network's name, its weights' sha256 and the shape,
so a process exports a shape once per machine. ``prepare`` exports the shapes a service expects before
its first request; another shape runs eagerly, and once it has come ``EXPORT_AFTER`` times its export is
made in the background. Every export and every compile is checked against the eager network on a probe
input before it is used (``_disagreement``).
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import os
import queue
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from app.execution import (
    DEFAULT_BATCH_WAIT_MS,
    DEFAULT_DEVICE,
    DEFAULT_PRECISION,
    DEFAULT_PRIORS,
    DEFAULT_RUNTIME,
    PRIORS_BACKENDS,
    BatchMax,
    Precision,
    PriorsBackend,
    RuntimeName,
)
from app.models.batching import BatchingForward, Forward, batch_size_for
from app.models.segmenter import ModelError

log = logging.getLogger("simplace.runtime")

#: Environment variable naming the export cache (default ~/.cache/simplace/exports).
EXPORT_DIR_ENV = "SIMPLACE_EXPORT_DIR"
#: Input shapes one network keeps exported sessions for; a shape beyond them runs eagerly.
MAX_SHAPES = 8
#: An export (or compile) is used only where it agrees with the eager network this closely on the probe
#: input: the largest logit difference, relative to the logits' range, and the share of probe pixels whose
#: label differs. Measured on real frames (runtimes.json): at most 3e-4 absolute on logits spanning tens.
EXPORT_TOLERANCE = 1e-3
EXPORT_LABEL_TOLERANCE = 1e-3
#: Bumped when the exported graph's inputs or outputs change, so old cache files are not read.
EXPORT_FORMAT = 1
#: A shape not prepared is exported in the background once it has run this many times: a frame size a
#: client keeps sending, not a one-off probe (each export costs 5-25 s of one core).
EXPORT_AFTER = 3
#: One export at a time per process: torch.export's tracing modes are process-wide state, and two exports
#: in two threads break each other.
_EXPORTING = threading.Lock()
#: Exports running in the background. They are native work that cannot be cancelled: a process must wait for
#: them before its interpreter shuts down, or the exporter's threads are torn down under it and the process
#: aborts ("terminate called without an active exception", status 134). The threads are not daemons, so the
#: interpreter waits for them in any case; ``finish_background`` waits saying so, as commands do at exit.
_BACKGROUND: set[threading.Thread] = set()
_BACKGROUND_GUARD = threading.Lock()
#: The ONNX exporter's own notices (torchvision's operators it skips, and the like): nothing a user can act
#: on. Moved to the debug level of this module's log instead of the console.
QUIET_LOGGERS = ("torch.onnx", "torch.onnx._internal.exporter._registration", "onnxscript")


class _ToDebug(logging.Filter):
    """Passes a third-party record on as one DEBUG line of ours and keeps it off the console."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            log.debug("%s: %s", record.name, record.getMessage())
            return False
        return True


_QUIET = _ToDebug()
for _name in QUIET_LOGGERS:
    logging.getLogger(_name).addFilter(_QUIET)


def background_work() -> list[str]:
    """The names of the exports still running in the background."""
    with _BACKGROUND_GUARD:
        return sorted(t.name for t in _BACKGROUND if t.is_alive())


def finish_background(say: Callable[[str], None] | None = None, timeout_s: float | None = None) -> bool:
    """Wait for the background exports (each finishes in 5-25 s and is kept for later runs); True where none
    is left running. ``say`` is told once what is waited for."""
    with _BACKGROUND_GUARD:
        running = [t for t in _BACKGROUND if t.is_alive()]
    if not running:
        return True
    if say is not None:
        names = ", ".join(t.name.removeprefix("onnx-export-") for t in running)
        say(f"finishing the runtime's export for input {names} (kept for later runs; seconds each)")
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    for t in running:
        t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
    return not any(t.is_alive() for t in running)


@dataclass(frozen=True)
class Execution:
    """Where and how a network runs (``SIMPLACE_DEVICE``, ``SIMPLACE_RUNTIME``, ``SIMPLACE_PRECISION``)."""

    device: str = DEFAULT_DEVICE
    runtime: RuntimeName = DEFAULT_RUNTIME
    precision: Precision = DEFAULT_PRECISION
    export_dir: Path | None = None
    #: Most images in one dynamically batched forward (``batching`` module): ``auto`` batches on CUDA only.
    #: 1 (no batching) unless the service asks: offline work sends its images in batches already.
    batch_max: BatchMax = 1
    batch_wait_ms: float = DEFAULT_BATCH_WAIT_MS
    #: Computations that may run the network at once (the service's ``max_concurrency``): OpenVINO keeps one
    #: stream for each, so two requests run side by side rather than one after the other.
    concurrency: int = 1
    #: Where the priors' passes over every pixel run (``app.execution.PriorsBackend``).
    priors: PriorsBackend = DEFAULT_PRIORS

    @classmethod
    def of(cls, args: Any) -> Execution:
        """From a command's ``--device``, ``--runtime`` and ``--precision`` (app/cli.py)."""
        return cls(str(args.device), args.runtime, args.precision, priors=getattr(args, "priors", DEFAULT_PRIORS))


#: What offline work (building, evaluating) uses unless told otherwise: eager PyTorch, the reference.
EAGER = Execution(runtime="eager")


def resolve_device(spec: str) -> torch.device:
    """``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` -> a device that exists here, or a ModelError saying why not."""
    s = spec.strip().lower()
    if s == "auto":
        return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    try:
        dev = torch.device(s)
    except RuntimeError:
        raise ModelError(f"unknown device {spec!r}; use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ModelError(f"device {spec!r} is not supported; use auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise ModelError(f"device {spec!r} was asked for but this machine has no usable CUDA GPU; use auto or cpu")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ModelError(f"device {spec!r} does not exist: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return dev


def resolve_priors(spec: PriorsBackend, device: torch.device) -> Literal["numpy", "torch"]:
    """``auto`` -> torch where the network runs on a GPU (its logits stay there), else NumPy."""
    if spec not in PRIORS_BACKENDS:
        raise ModelError(f"unknown priors backend {spec!r}; use {', '.join(PRIORS_BACKENDS)}")
    if spec == "auto":
        return "torch" if device.type == "cuda" else "numpy"
    return spec


def _importable(*modules: str) -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in modules)


#: What each exported-graph runtime needs installed.
_NEEDS = {"onnx": ("onnxruntime", "onnxscript"), "openvino": ("openvino", "onnxscript")}


def onnx_available() -> bool:
    return _importable(*_NEEDS["onnx"])


def openvino_available() -> bool:
    return _importable(*_NEEDS["openvino"])


def resolve_runtime(
    runtime: RuntimeName, device: torch.device, precision: Precision
) -> Literal["eager", "openvino", "onnx", "compile"]:
    """The runtime that ``runtime`` means on ``device``, or a ModelError for a combination that cannot run."""
    if precision == "fp16" and runtime not in ("auto", "eager"):
        # the exported graphs and inductor's kernels are made in fp32: they would silently ignore fp16
        raise ModelError(f"precision fp16 runs with runtime eager (or auto), not {runtime}")
    if runtime == "auto":
        if device.type != "cpu" or precision != "fp32":
            return "eager"
        return "openvino" if openvino_available() else "onnx" if onnx_available() else "eager"
    if runtime in ("onnx", "openvino"):
        if device.type != "cpu":
            raise ModelError(f"runtime {runtime} runs on the CPU here; on a GPU use runtime eager (or auto)")
        if not (onnx_available() if runtime == "onnx" else openvino_available()):
            need = _NEEDS[runtime]
            raise ModelError(f"runtime {runtime} needs {' and '.join(need)}: pip install {' '.join(need)}")
    if runtime not in ("eager", "openvino", "onnx", "compile"):
        raise ModelError(f"unknown runtime {runtime!r}; use auto, eager, openvino, onnx or compile")
    return runtime


def default_export_dir() -> Path:
    env = os.environ.get(EXPORT_DIR_ENV)
    return Path(env) if env else Path.home() / ".cache" / "simplace" / "exports"


def _probe(shape: tuple[int, int]) -> Tensor:
    """The fixed input a runtime's output is compared with eager's on."""
    return torch.from_numpy(np.random.default_rng(0).standard_normal((1, 3, *shape)).astype(np.float32))


def _disagreement(got: NDArray[np.floating], ref: NDArray[np.floating]) -> str | None:
    """Why a runtime's logits on the probe do not stand for the eager network's, or None where they do."""
    if got.shape != ref.shape:
        return f"logits of shape {got.shape}, the network's {ref.shape}"
    span = float(ref.max() - ref.min()) or 1.0
    diff = float(np.abs(got - ref).max()) / span
    flips = float((got.argmax(1) != ref.argmax(1)).mean())
    if diff > EXPORT_TOLERANCE or flips > EXPORT_LABEL_TOLERANCE:
        return f"logits {diff:.2e} of their range apart, {flips:.2e} of the labels"
    return None


class EagerForward:
    """The module on a device in a precision; inputs come from the CPU, outputs stay on the device as float32.

    ``Segmenter.run`` brings them to the CPU after restoring the image's size there; ``Segmenter.run_on_device``
    leaves the logits where they are, for priors that run on the device (``app.models.device_logits``).
    """

    def __init__(self, module: nn.Module, device: torch.device, precision: Precision = "fp32") -> None:
        self.device = device
        self.dtype = torch.float16 if precision == "fp16" else torch.float32
        self.module = module.eval().to(device=device, dtype=self.dtype)
        self._fwf = getattr(self.module, "forward_with_features", None)

    @torch.inference_mode()
    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        x = x.to(self.device, self.dtype, non_blocking=True)
        out = self._fwf(x) if callable(self._fwf) else self.module(x)
        logits, feats = (out[0], out[1]) if isinstance(out, tuple | list) else (out, None)
        return logits.float(), (None if feats is None else feats.float())

    def describe(self) -> str:
        return f"eager PyTorch {torch.__version__} on {self.device}" + (", fp16" if self.dtype == torch.float16 else "")


class _WithFeatures(nn.Module):
    """The graph an export holds: image in, (logits, features) out."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self.module.forward_with_features(x)  # type: ignore[operator]


#: An exported graph ready to run: the (1, 3, h, w) float32 image in, its (logits, features) out.
Session = Callable[[NDArray[np.float32]], tuple[NDArray[np.float32], NDArray[np.float32]]]


class ExportedForward:
    """A built-in network run from its ONNX export, one session per input shape, eager where none is ready.

    The export, its cache and its check against the eager network are the same whatever runs the graph; a
    subclass says only how a session is opened (``_session``) and what it is called (``runtime_name``)."""

    runtime_name = "an exported graph"

    def __init__(self, module: nn.Module, name: str, weights_sha256: str, threads: int | None,
                 export_dir: Path | None = None) -> None:  # fmt: skip
        self.module = module.eval()
        self.eager = EagerForward(self.module, torch.device("cpu"))
        self.name = name
        self.sha = weights_sha256
        self.threads = threads
        self.export_dir = export_dir or default_export_dir()
        self._sessions: dict[tuple[int, int], Session] = {}
        self._pending: set[tuple[int, int]] = set()
        self._seen: dict[tuple[int, int], int] = {}
        self._failed: set[tuple[int, int]] = set()
        self._lock = threading.Lock()

    def _session(self, path: Path) -> Session:
        raise NotImplementedError

    # ------------------------------------------------------------------ running
    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        shape = (int(x.shape[2]), int(x.shape[3]))
        sess = self._sessions.get(shape)
        if sess is None:
            self._export_later(shape)
            return self.eager(x)
        outs = [sess(x[i : i + 1].numpy()) for i in range(x.shape[0])]  # exported for batch 1
        logits = torch.from_numpy(np.concatenate([o[0] for o in outs]))
        return logits, torch.from_numpy(np.concatenate([o[1] for o in outs]))

    def describe(self) -> str:
        ready = ", ".join(f"{h}x{w}" for h, w in sorted(self._sessions)) or "none yet"
        return f"{self.runtime_name} on the CPU (exported input shapes: {ready})"

    # ------------------------------------------------------------------ exporting
    def path_for(self, shape: tuple[int, int]) -> Path:
        h, w = shape
        return self.export_dir / f"{self.name}-{self.sha[:16]}-{h}x{w}-b1-v{EXPORT_FORMAT}.onnx"

    def prepare(self, shape: tuple[int, int]) -> bool:
        """Export (or load the cached export of) one input shape now; False where it could not be used."""
        if shape in self._sessions:
            return True
        if len(self._sessions) >= MAX_SHAPES or shape in self._failed:
            return False
        try:
            sess = self._load_or_export(shape)
        except Exception as e:  # an export that fails leaves the shape eager, never the request failed
            where = {"network": self.name, "shape": f"{shape[0]}x{shape[1]}", "error": str(e)[:300]}
            log.warning("ONNX export failed; this shape runs eagerly", extra=where)
            with self._lock:
                self._failed.add(shape)
            return False
        with self._lock:
            self._sessions[shape] = sess
        return True

    def _export_later(self, shape: tuple[int, int]) -> None:
        with self._lock:
            self._seen[shape] = seen = self._seen.get(shape, 0) + 1
            cached = seen == 1 and self.path_for(shape).is_file()  # an earlier run's export: loaded at once
            if (seen < EXPORT_AFTER and not cached) or shape in self._pending or shape in self._failed:
                return
            if len(self._sessions) >= MAX_SHAPES:
                return
            self._pending.add(shape)

        def work() -> None:
            try:
                self.prepare(shape)
            finally:
                with self._lock:
                    self._pending.discard(shape)
                with _BACKGROUND_GUARD:
                    _BACKGROUND.discard(threading.current_thread())

        thread = threading.Thread(target=work, name=f"onnx-export-{shape[0]}x{shape[1]}")
        with _BACKGROUND_GUARD:
            _BACKGROUND.add(thread)
        thread.start()

    def _load_or_export(self, shape: tuple[int, int]) -> Session:
        path = self.path_for(shape)
        if path.is_file():
            try:
                sess = self._session(path)
                self._check(sess, shape)
                return sess
            except Exception as e:  # a truncated or foreign file: made again
                where = {"path": str(path), "error": str(e)[:200]}
                log.warning("cached ONNX export unusable; exporting again", extra=where)
        where = {"network": self.name, "shape": f"{shape[0]}x{shape[1]}", "path": str(path)}
        log.info("exporting to ONNX (once per network, weights and input shape)", extra=where)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part.onnx")
        os.close(fd)
        try:
            # a copy: tracing must not share the module a serving thread is running
            graph = _WithFeatures(copy.deepcopy(self.module))
            with _EXPORTING, torch.no_grad(), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the exporter's progress lines and deprecation notes
                torch.onnx.export(graph, (torch.zeros(1, 3, *shape),), tmp, dynamo=True, optimize=True,
                                  external_data=False, input_names=["x"], output_names=["logits", "features"],
                                  verbose=False)  # fmt: skip
            sess = self._session(Path(tmp))
            self._check(sess, shape)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)  # a partial export never looks like a finished one
        finally:
            Path(tmp).unlink(missing_ok=True)
        return sess

    def _check(self, sess: Session, shape: tuple[int, int]) -> None:
        """The session must give the eager network's logits and labels on the probe input."""
        x = _probe(shape)
        why = _disagreement(sess(x.numpy())[0], self.eager(x)[0].cpu().numpy())
        if why:
            raise ModelError(f"the export disagrees with the network: {why}")


class OnnxForward(ExportedForward):
    """The export run by ONNX Runtime (its graph optimisations on; one session serves every thread)."""

    def __init__(self, module: nn.Module, name: str, weights_sha256: str, threads: int | None,
                 export_dir: Path | None = None) -> None:  # fmt: skip
        super().__init__(module, name, weights_sha256, threads, export_dir)
        import onnxruntime as ort

        self._ort = ort
        self.runtime_name = f"ONNX Runtime {ort.__version__}"

    def _session(self, path: Path) -> Session:
        ort = self._ort
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if self.threads:
            opts.intra_op_num_threads = self.threads
            opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])

        def run(x: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
            logits, feats = sess.run(None, {"x": x})
            return logits, feats

        return run


class OpenVinoForward(ExportedForward):
    """The export compiled by OpenVINO for the CPU, in fp32 (its default on some CPUs is bf16, which moves
    labels), with one stream per computation the caller runs at once (``concurrency``): a compiled model
    runs one inference per stream, and a lone request uses its own ``threads`` only."""

    def __init__(self, module: nn.Module, name: str, weights_sha256: str, threads: int | None,
                 export_dir: Path | None = None, concurrency: int = 1) -> None:  # fmt: skip
        super().__init__(module, name, weights_sha256, threads, export_dir)
        import openvino

        self._ov = openvino
        self._core = openvino.Core()
        self.concurrency = max(1, concurrency)
        self.runtime_name = f"OpenVINO {openvino.get_version().split('-')[0]}"

    def _session(self, path: Path) -> Session:
        config: dict[str, Any] = {
            "INFERENCE_PRECISION_HINT": "f32",
            "NUM_STREAMS": self.concurrency,
            # pinned streams of two processes (or replicas on one host) would share cores: the OS places them
            "ENABLE_CPU_PINNING": False,
        }
        if self.threads:
            config["INFERENCE_NUM_THREADS"] = self.threads * self.concurrency
        compiled = self._core.compile_model(str(path), "CPU", config)
        shapes = [tuple(int(d) for d in out.get_shape()) for out in compiled.outputs[:2]]
        idle: queue.SimpleQueue[Any] = queue.SimpleQueue()  # an infer request holds its buffers: one per caller
        tensor = self._ov.Tensor

        def run(x: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
            try:
                req = idle.get_nowait()
            except queue.Empty:
                req = compiled.create_infer_request()
            # written straight into arrays of the caller's own, not copied out of the request (13 MB of logits)
            logits, feats = (np.empty(s, np.float32) for s in shapes)
            try:
                req.set_output_tensor(0, tensor(logits, shared_memory=True))
                req.set_output_tensor(1, tensor(feats, shared_memory=True))
                req.infer({0: np.ascontiguousarray(x)}, share_inputs=True, share_outputs=True)
            finally:
                idle.put(req)
            return logits, feats

        return run


class CompiledForward:
    """The module compiled by ``torch.compile`` (inductor) for each prepared input shape; others run eagerly.

    Only shapes compiled by ``prepare`` (before the first request) take the compiled code: a compile takes
    seconds to minutes, and is never started by a request. Inductor keeps its compiled kernels on disk
    (``TORCHINDUCTOR_CACHE_DIR``), so a later start of the same network and shape compiles in seconds.
    """

    def __init__(self, module: nn.Module, device: torch.device) -> None:
        self.eager = EagerForward(module, device)
        fwf = getattr(self.eager.module, "forward_with_features", None)
        self._compiled = torch.compile(fwf if callable(fwf) else self.eager.module, dynamic=False)
        self._ready: set[tuple[int, int]] = set()

    @torch.inference_mode()
    def __call__(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        if (int(x.shape[2]), int(x.shape[3])) not in self._ready:
            return self.eager(x)
        xd = x.to(self.eager.device)
        outs = [self._compiled(xd[i : i + 1]) for i in range(x.shape[0])]  # compiled for batch 1
        return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])

    def prepare(self, shape: tuple[int, int]) -> bool:
        """Compile one input shape now (checked against eager); False where it could not be used."""
        if shape in self._ready:
            return True
        if len(self._ready) >= MAX_SHAPES:
            return False
        x = _probe(shape)
        try:
            with _EXPORTING, torch.inference_mode():  # one compile at a time, as for exports
                got = self._compiled(x.to(self.eager.device))[0].cpu().numpy()
                why = _disagreement(got, self.eager(x)[0].cpu().numpy())
            if why:
                raise ModelError(f"the compiled network disagrees with the eager one: {why}")
        except Exception as e:
            where = {"shape": f"{shape[0]}x{shape[1]}", "error": str(e)[:300]}
            log.warning("torch.compile failed; this shape runs eagerly", extra=where)
            return False
        self._ready.add(shape)
        return True

    def describe(self) -> str:
        ready = ", ".join(f"{h}x{w}" for h, w in sorted(self._ready)) or "none yet"
        return f"torch.compile (inductor) {torch.__version__} on {self.eager.device} (compiled input shapes: {ready})"


def make_forward(module: nn.Module, name: str, weights_sha256: str, threads: int | None,
                 execution: Execution) -> tuple[Forward, str, Callable[[tuple[int, int]], bool] | None]:  # fmt: skip
    """The forward a built-in network runs with, what to call it, and how to prepare an input shape."""
    device = resolve_device(execution.device)
    runtime = resolve_runtime(execution.runtime, device, execution.precision)
    if execution.precision == "fp16" and device.type == "cpu":
        log.warning(
            "precision fp16 on the CPU runs PyTorch's half-precision kernels, several times slower than fp32 "
            "(benchmarks/accuracy/TABLE.md, 'Half precision'): a way to measure fp16's effect, not to serve"
        )
    fwd: Forward
    prepare: Callable[[tuple[int, int]], bool] | None
    if runtime in ("onnx", "openvino"):
        exported: ExportedForward = (
            OnnxForward(module, name, weights_sha256, threads, execution.export_dir)
            if runtime == "onnx"
            else OpenVinoForward(module, name, weights_sha256, threads, execution.export_dir, execution.concurrency)
        )
        fwd, prepare = exported, exported.prepare
    elif runtime == "compile":
        comp = CompiledForward(module, device)
        fwd, prepare = comp, comp.prepare
    else:
        fwd, prepare = EagerForward(module, device, execution.precision), None
    batch = batch_size_for(execution.batch_max, device)
    if batch > 1:
        fwd = BatchingForward(fwd, batch, execution.batch_wait_ms / 1e3)
    return fwd, runtime, prepare

"""Dynamic batching: concurrent requests share a forward and each gets the answer it would have got alone."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from app.models.batching import BatchingForward, batch_size_for
from app.models.runtime import EagerForward, Execution, make_forward
from app.settings import Settings
from tests.conftest import REPO
from tests.helpers import synthetic_torchscript, write_scenes

#: A batched convolution sums in the same order per image as a single one on this CPU; the bound allows
#: for a BLAS that blocks a batch differently (float32 rounding of 8 products).
TOL = 1e-5


class Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.calls: list[int] = []  # the batch size of every forward it ran

    def forward_with_features(self, x: Tensor) -> tuple[Tensor, Tensor]:
        self.calls.append(int(x.shape[0]))
        y = self.conv(x)
        return y, y.mean(dim=(2, 3))


def _images(n: int, h: int = 8, w: int = 12) -> list[Tensor]:
    g = torch.Generator().manual_seed(1)
    return [torch.rand(1, 3, h, w, generator=g) for _ in range(n)]


def _concurrently(fwd: BatchingForward, xs: list[Tensor]) -> list[tuple[Tensor, Tensor | None]]:
    start = threading.Barrier(len(xs))

    def call(x: Tensor) -> tuple[Tensor, Tensor | None]:
        start.wait(timeout=10)  # all callers arrive together, as a burst of requests does
        return fwd(x)

    with ThreadPoolExecutor(len(xs)) as pool:
        return list(pool.map(call, xs, timeout=30))


def test_concurrent_calls_share_forwards_and_each_gets_its_own_answer() -> None:
    net = Net()
    alone = EagerForward(net, torch.device("cpu"))
    xs = _images(6)
    want = [alone(x) for x in xs]
    net.calls.clear()
    fwd = BatchingForward(alone, max_batch=4, max_wait_s=0.5)
    got = _concurrently(fwd, xs)
    for (gl, gf), (wl, wf) in zip(got, want, strict=True):
        assert gl.shape == wl.shape == (1, 4, 8, 12)
        torch.testing.assert_close(gl, wl, rtol=0, atol=TOL)
        assert gf is not None and wf is not None
        torch.testing.assert_close(gf, wf, rtol=0, atol=TOL)
    # six callers, at most four a batch: fewer forwards than calls, none larger than allowed, all counted
    assert sum(net.calls) == 6 and max(net.calls) <= 4 and len(net.calls) < 6
    assert fwd.sizes == {n: net.calls.count(n) for n in set(net.calls)}


def test_a_full_batch_runs_without_waiting_out_the_window() -> None:
    net = Net()
    fwd = BatchingForward(EagerForward(net, torch.device("cpu")), max_batch=3, max_wait_s=60.0)
    got = _concurrently(fwd, _images(3))  # a 60 s window: only a full batch can answer inside the timeout
    assert len(got) == 3 and net.calls == [3]


def test_images_of_other_sizes_never_share_a_batch() -> None:
    net = Net()
    fwd = BatchingForward(EagerForward(net, torch.device("cpu")), max_batch=4, max_wait_s=0.3)
    xs = _images(2, 8, 12) + _images(2, 6, 10)
    got = _concurrently(fwd, xs)
    assert [tuple(g[0].shape[2:]) for g in got] == [(8, 12), (8, 12), (6, 10), (6, 10)]
    assert sorted(net.calls) == [2, 2]


def test_an_error_in_the_batched_forward_reaches_every_caller() -> None:
    def broken(x: Tensor) -> tuple[Tensor, Tensor | None]:
        raise RuntimeError(f"out of memory for {x.shape[0]} images")

    fwd = BatchingForward(broken, max_batch=2, max_wait_s=5.0)
    start = threading.Barrier(2)

    def call(x: Tensor) -> str:
        start.wait(timeout=10)
        try:
            fwd(x)
        except RuntimeError as e:
            return str(e)
        return "no error"

    with ThreadPoolExecutor(2) as pool:
        assert list(pool.map(call, _images(2), timeout=30)) == ["out of memory for 2 images"] * 2


def test_a_lone_call_waits_at_most_the_window_and_batches_pass_through() -> None:
    net = Net()
    fwd = BatchingForward(EagerForward(net, torch.device("cpu")), max_batch=4, max_wait_s=0.01)
    x = _images(1)[0]
    torch.testing.assert_close(fwd(x)[0], net.conv(x), rtol=0, atol=TOL)
    fwd(torch.cat(_images(2)))  # an offline batch is run as it is
    assert net.calls == [1, 2] and fwd.sizes == {1: 1}
    assert "batching up to 4 images within 10 ms" in fwd.describe()


def test_batching_is_on_by_default_on_a_gpu_only_and_refuses_nonsense() -> None:
    assert batch_size_for("auto", torch.device("cpu")) == 1
    assert batch_size_for("auto", torch.device("cuda")) == 8
    assert batch_size_for(3, torch.device("cpu")) == 3
    with pytest.raises(ValueError, match="at least 1"):
        batch_size_for(0, torch.device("cpu"))
    with pytest.raises(ValueError, match="batch_max must be 'auto' or at least 1"):
        Settings(batch_max=0, auth="off")
    assert Settings(batch_max="auto", auth="off").batch_max == "auto"
    assert Settings(batch_max=4, auth="off").batch_max == 4
    net = Net()
    fwd, runtime, _ = make_forward(net, "net", "0" * 64, 1, Execution(runtime="eager", batch_max=4))
    assert runtime == "eager" and isinstance(fwd, BatchingForward) and fwd.max_batch == 4
    plain, _, _ = make_forward(net, "net", "0" * 64, 1, Execution(runtime="eager", batch_max="auto"))
    assert isinstance(plain, EagerForward)  # auto on this CPU: no batching


def _padding(frames: Path, segmenter: str, weights_dir: Path | None, pads: str, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, str(REPO / "benchmarks" / "performance" / "batching.py"), "--images", str(frames),
           "--segmenter", segmenter, "--padding", pads, "--out", str(out)]  # fmt: skip
    if weights_dir:
        cmd += ["--weights-dir", str(weights_dir)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return dict(json.loads(out.read_text())["padding"])


def test_the_padding_measurement_cuts_its_padding_off_exactly(tmp_path: Path) -> None:
    """A network whose every pixel sees only itself: padding, cut off again, changes no label."""
    frames = write_scenes(tmp_path / "frames", 2, "place", 0, 48, 64)
    pads = _padding(frames, str(synthetic_torchscript(tmp_path / "net")), None, "0,8,24", tmp_path / "p.json")
    for pad in ("0", "8", "24"):
        assert pads[pad]["labels_changed_max"] == 0.0 and pads[pad]["road_labels_changed"] == 0.0


def test_padding_moves_a_real_networks_labels(camvid: Path, weights_dir: Path, tmp_path: Path) -> None:
    """Why the batcher keeps one bucket per input size (benchmarks/performance/batching.py --padding)."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for f in sorted((camvid / "test").glob("Seq05VD_*.png"))[:2]:
        (frames / f.name).symlink_to(f)
    pads = _padding(frames, "espnet-camvid", weights_dir, "0,32", tmp_path / "p.json")
    assert pads["0"]["labels_changed_max"] == 0.0
    assert pads["32"]["labels_changed"] > 1e-4

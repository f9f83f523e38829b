"""One writer at a time (app/store/locks.py): a second writer is refused at once or waits, a crashed holder's
lock is taken over, a writer that lost its lock publishes nothing, and two `simplace index add` started
together end with one refused and a version that equals a build of its names, row for row."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import app.cli
from app.store.format import current_version
from app.store.locks import LOCK_FILE, LockLost, WriterBusy, acquire, lock_holder, release, writer_lock
from app.store.reader import ReferenceIndex
from app.store.versions import set_current, version_numbers
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_torchscript, write_scenes

ROWS = ("logits", "coverage", "descriptors", "confidence", "thumbnails")


def _hold_in_child(root: Path, seconds: float, operation: str = "add") -> subprocess.Popen[str]:
    """Another process that takes the lock, says so on stdout, and holds it for ``seconds``."""
    code = textwrap.dedent(f"""
        import time
        from app.store.locks import writer_lock
        with writer_lock({str(root)!r}, {operation!r}):
            print("held", flush=True)
            time.sleep({seconds})
    """)
    child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdout.readline().strip() == "held"
    return child


def _write_lock(root: Path, **holder: object) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_FILE
    info = {"operation": "add", "host": socket.gethostname(), "since": "2026-01-01T00:00:00+00:00",
            "token": "f" * 32, **holder}  # fmt: skip
    path.write_text(json.dumps(info))
    return path


def test_a_second_writer_is_refused_with_what_holds_the_lock(tmp_path: Path) -> None:
    child = _hold_in_child(tmp_path, 30, "add")
    try:
        held = lock_holder(tmp_path)
        assert held is not None and held["pid"] == child.pid and held["operation"] == "add"
        started = time.monotonic()
        with pytest.raises(
            WriterBusy, match=rf"being changed by add \(pid {child.pid} on {socket.gethostname()}, since "
        ):
            acquire(tmp_path, "remove")
        assert time.monotonic() - started < 2  # at once
    finally:
        child.kill()
        child.wait()


def test_a_waiting_writer_goes_on_when_the_holder_ends(tmp_path: Path) -> None:
    child = _hold_in_child(tmp_path, 1.5)
    started = time.monotonic()
    with writer_lock(tmp_path, "remove", wait_s=30) as lock:
        waited = time.monotonic() - started
        assert lock_holder(tmp_path)["token"] == lock.info["token"]  # type: ignore[index]
    child.wait()
    assert 0.5 < waited < 15 and not (tmp_path / LOCK_FILE).exists()  # released on exit
    child = _hold_in_child(tmp_path, 30)
    try:
        with pytest.raises(WriterBusy, match=r"after waiting 0\.5 s"):
            acquire(tmp_path, "remove", wait_s=0.5)
    finally:
        child.kill()
        child.wait()


def test_a_crashed_holder_on_this_host_is_taken_over(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    child = _hold_in_child(tmp_path, 30)
    child.kill()  # SIGKILL: no cleanup, the lock file stays
    child.wait()
    assert (tmp_path / LOCK_FILE).exists()
    with writer_lock(tmp_path, "add"):
        pass
    assert "took over the writer lock of add" in capsys.readouterr().err
    # a pid that runs again, but another process than the one that took the lock (its start time differs)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        _write_lock(tmp_path, pid=sleeper.pid, pid_start=1)
        with writer_lock(tmp_path, "add"):
            pass
        # the same pid with its real start time is alive: refused
        _write_lock(tmp_path, pid=sleeper.pid)
        with pytest.raises(WriterBusy):
            acquire(tmp_path, "add")
    finally:
        sleeper.kill()
        sleeper.wait()


def test_another_hosts_lock_counts_until_its_lease_runs_out(tmp_path: Path) -> None:
    path = _write_lock(tmp_path, host="another-machine", pid=1, lease_s=60)
    with pytest.raises(WriterBusy, match="on another-machine"):
        acquire(tmp_path, "add", lease_s=60)
    old = time.time() - 61
    os.utime(path, (old, old))  # untouched for longer than the lease: its holder is gone
    with writer_lock(tmp_path, "add", lease_s=60):
        assert lock_holder(tmp_path)["host"] == socket.gethostname()  # type: ignore[index]


def test_a_holder_keeps_its_lease_by_touching_it(tmp_path: Path) -> None:
    with writer_lock(tmp_path, "add", lease_s=0.4):
        time.sleep(1.2)  # three leases: renewed every 0.1 s
        held = lock_holder(tmp_path)
        assert held is not None and held["age_s"] < 0.4
        errors: list[BaseException] = []  # so another writer (here a thread), judging by its age, leaves it
        t = threading.Thread(target=lambda: _try_acquire(tmp_path, errors, 0.4))
        t.start()
        t.join()
        assert len(errors) == 1 and isinstance(errors[0], WriterBusy)


def _try_acquire(root: Path, errors: list[BaseException], lease_s: float | None = None) -> None:
    try:
        release(acquire(root, "prune", lease_s=lease_s))
    except BaseException as e:
        errors.append(e)


def test_the_lock_is_reentrant_within_a_thread_and_exclusive_across_threads(tmp_path: Path) -> None:
    with writer_lock(tmp_path, "add") as outer:
        with writer_lock(tmp_path, "switch") as inner:
            assert inner is outer
        assert (tmp_path / LOCK_FILE).exists()  # the inner release leaves the command's hold
        errors: list[BaseException] = []
        t = threading.Thread(target=lambda: _try_acquire(tmp_path, errors))
        t.start()
        t.join()
        assert len(errors) == 1 and isinstance(errors[0], WriterBusy)
    assert not (tmp_path / LOCK_FILE).exists()


def test_a_writer_that_lost_its_lock_does_not_switch_current(tmp_path: Path) -> None:
    (tmp_path / "versions" / "1").mkdir(parents=True)
    (tmp_path / "versions" / "2").mkdir(parents=True)
    for n in (1, 2):
        (tmp_path / "versions" / str(n) / "manifest.json").write_text("{}")
    lock = acquire(tmp_path, "add")
    try:
        set_current(tmp_path, 1)
        assert current_version(tmp_path) == 1
        _write_lock(tmp_path, pid=os.getpid(), token="0" * 32)  # taken over while this writer was paused
        with pytest.raises(LockLost, match="no longer this process's"):
            set_current(tmp_path, 2)
        assert current_version(tmp_path) == 1
    finally:
        release(lock)


# ----------------------------------------------------------------------------- the two adds


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "app.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})  # fmt: skip


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True)


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("two-adds")
    net = synthetic_torchscript(root / "net")
    out = {"net": net, "A": root / "A", "B": root / "B", "C": root / "C", "root": root}
    for j, place in enumerate("ABCDEF"):
        write_scenes(out["A"], 6, f"place{place}", 37 * j)
    write_scenes(out["B"], 5, "placeX", 500)
    write_scenes(out["C"], 5, "placeY", 900)
    for name, parts in (("AB", "AB"), ("AC", "AC"), ("ABC", "ABC")):
        for part in parts:
            shutil.copytree(out[part], root / name, dirs_exist_ok=True)
        out[name] = root / name
    base = root / "base"
    assert (
        _run("index", "build", "--images", str(out["A"]), "--segmenter", str(net), "--out", str(base)).returncode == 0
    )
    out["base"] = base
    return out


def _rows_by_name(idx: ReferenceIndex) -> dict[str, dict[str, np.ndarray]]:
    return {r.name: {a: np.asarray(getattr(idx, a)[r.id]) for a in ROWS} for r in idx.references}


def _equals_a_build_of_its_names(index: Path, drives: dict[str, Path], images: Path) -> None:
    built = build_index(images, drives["root"] / f"built-{index.parent.name}-{images.name}",
                        str(drives["net"]), progress=False)  # fmt: skip
    got, want = _rows_by_name(ReferenceIndex(index)), _rows_by_name(ReferenceIndex(built))
    assert sorted(got) == sorted(want)
    for name, row in got.items():
        for a in ROWS:
            assert np.array_equal(row[a], want[name][a]), (name, a)
    x, y = ReferenceIndex(index), ReferenceIndex(built)
    for a in ("calibration", "corrections", "sigma_ref", "mean_logits"):
        np.testing.assert_allclose(getattr(x, a), getattr(y, a), rtol=0, atol=1e-5, err_msg=a)


def test_two_adds_started_together_one_is_refused_and_the_version_is_a_build_of_its_names(
    drives: dict[str, Path], tmp_path: Path
) -> None:
    index = tmp_path / "index"
    shutil.copytree(drives["base"], index)
    # the first add holds the lock across its rows (paused there), so the second surely starts during it
    first = _cli("index", "add", "--index", str(index), "--images", str(drives["B"]),
                 env={"SIMPLACE_FAILPOINT": "rows:sleep=3"})  # fmt: skip
    deadline = time.monotonic() + 30
    while lock_holder(index) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    second = _run("index", "add", "--index", str(index), "--images", str(drives["C"]))
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert second.returncode == 75, second.stderr
    assert f"being changed by add (pid {first.pid} on {socket.gethostname()}" in second.stderr
    assert "Traceback" not in second.stderr and "Traceback" not in err
    assert version_numbers(index) == [1, 2] and not list((index / "versions").glob("*.partial"))
    _equals_a_build_of_its_names(index, drives, drives["AB"])
    # started together with no pause at all: each either publishes or is refused, never a mixed version
    racers = {d: _cli("index", "add", "--index", str(index), "--images", str(drives[d]), "--prefix", f"{d}2/")
              for d in ("B", "C")}  # fmt: skip
    codes = {d: (p.wait(timeout=120), p.stderr.read() if p.stderr else "") for d, p in racers.items()}
    assert all(rc in (0, 75) for rc, _ in codes.values()) and any(rc == 0 for rc, _ in codes.values()), codes
    expected = tmp_path / "expected"
    shutil.copytree(drives["AB"], expected)
    for d, (rc, _) in codes.items():
        if rc == 0:
            shutil.copytree(drives[d], expected / f"{d}2")
    _equals_a_build_of_its_names(index, drives, expected)


def test_a_second_add_with_wait_goes_on_from_the_first_ones_version(drives: dict[str, Path], tmp_path: Path) -> None:
    index = tmp_path / "index"
    shutil.copytree(drives["base"], index)
    # paused long enough that the second command's own start (seconds on a loaded machine) falls inside the hold
    first = _cli("index", "add", "--index", str(index), "--images", str(drives["B"]),
                 env={"SIMPLACE_FAILPOINT": "rows:sleep=8"})  # fmt: skip
    deadline = time.monotonic() + 30
    while lock_holder(index) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    second = _run("index", "add", "--index", str(index), "--images", str(drives["C"]), "--wait", "120")
    assert first.wait(timeout=120) == 0 and second.returncode == 0, second.stderr
    assert "waiting up to" in second.stderr and "for add (pid" in second.stderr
    m = ReferenceIndex(index).manifest["version"]
    assert version_numbers(index) == [1, 2, 3] and m["parent"] == 2 and m["added"] == 5
    _equals_a_build_of_its_names(index, drives, drives["ABC"])


def test_every_writing_command_takes_the_lock(
    drives: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    index = tmp_path / "index"
    shutil.copytree(drives["base"], index)
    child = _hold_in_child(index, 60, "ingest")
    try:
        commands = [
            ("index", "build", "--images", str(drives["A"]), "--segmenter", str(drives["net"]), "--out", str(index)),
            ("index", "add", "--index", str(index), "--images", str(drives["B"])),
            ("index", "remove", "--index", str(index), "--places", "placeA"),
            ("index", "rollback", "--index", str(index), "--to", "1"),
            ("index", "prune", str(index), "--keep-versions", "1"),
            ("index", "calibrate", "--index", str(index), "--geometry", "48x128"),
            ("index", "calibrate", "--index", str(index), "--clear"),
        ]
        for cmd in commands:  # in this process: the lock's refusal comes before any network loads
            assert app.cli.main(list(cmd)) == 75, cmd
            assert f"being changed by ingest (pid {child.pid}" in capsys.readouterr().err, cmd
        assert version_numbers(index) == [1]
    finally:
        child.kill()
        child.wait()

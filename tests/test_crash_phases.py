"""Crash safety by fault injection (app/store/failpoints.py): a writer failed at each of its phases leaves
CURRENT on a complete version that verifies, and the same command run again completes to the index an
uninterrupted run gives. Every phase is failed in this process (the failpoint raises: fast); the phases around
the switch are also killed by SIGKILL in a subprocess, whose lock the next run takes over."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.store.failpoints import FAILPOINT_ENV, PHASES, FailpointError
from app.store.format import current_version, verify_files
from app.store.locks import LOCK_FILE
from app.store.reader import ReferenceIndex
from app.store.versions import version_numbers
from tests.conftest import REPO
from tests.helpers import synthetic_torchscript, write_scenes

ROWS = ("logits", "coverage", "descriptors", "confidence", "thumbnails")
SET_WIDE = ("calibration", "corrections", "sigma_ref", "mean_logits")


def _main(*args: str, phase: str | None = None) -> int:
    """The command in this process; with ``phase``, failed there (the failpoint raises)."""
    import app.cli

    with pytest.MonkeyPatch.context() as mp:
        if phase is None:
            mp.delenv(FAILPOINT_ENV, raising=False)
        else:
            mp.setenv(FAILPOINT_ENV, f"{phase}:raise")
        if phase is None:
            return app.cli.main(list(args))
        with pytest.raises(FailpointError):
            app.cli.main(list(args))
        return -1


def _cli(*args: str, phase: str | None = None) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != FAILPOINT_ENV}
    if phase is not None:
        env[FAILPOINT_ENV] = phase
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("crash")
    out = {"root": root, "net": synthetic_torchscript(root / "net")}
    for j, place in enumerate("ABCDEF"):
        write_scenes(root / "A", 5, f"place{place}", 37 * j)
    write_scenes(root / "B", 4, "placeX", 500)
    shutil.copytree(root / "A", root / "AB")
    shutil.copytree(root / "B", root / "AB", dirs_exist_ok=True)
    out.update(A=root / "A", B=root / "B", AB=root / "AB")
    for name, images in (("base", "A"), ("whole", "AB")):
        rc = _cli("index", "build", "--images", str(out[images]), "--segmenter", str(out["net"]), "--out",
                  str(root / name))  # fmt: skip
        assert rc.returncode == 0, rc.stderr
        out[name] = root / name
    return out


def _same(x: ReferenceIndex, y: ReferenceIndex) -> None:
    assert [r.name for r in x.references] == [r.name for r in y.references]
    for a in ROWS:
        assert np.array_equal(np.asarray(getattr(x, a)), np.asarray(getattr(y, a))), a
    for a in SET_WIDE:
        np.testing.assert_allclose(getattr(x, a), getattr(y, a), rtol=0, atol=1e-6, err_msg=a)


def _killed(rc: subprocess.CompletedProcess[str]) -> None:
    assert rc.returncode == -signal.SIGKILL, (rc.returncode, rc.stderr[-2000:])


@pytest.mark.parametrize("phase", PHASES)
def test_an_add_failed_at_each_phase_leaves_a_verified_current_and_completes_when_run_again(
    phase: str, sets: dict[str, Path], tmp_path: Path
) -> None:
    index = tmp_path / "index"
    shutil.copytree(sets["base"], index)
    add = ("index", "add", "--index", str(index), "--images", str(sets["B"]))
    _main(*add, phase=phase)
    # CURRENT is on a complete version that verifies: the old one, or once switched the new one
    assert verify_files(index) == []
    assert current_version(index) == (2 if phase == "current" else 1)
    ReferenceIndex(index)  # opens, verifying every checksum
    assert _main(*add) == 0
    assert current_version(index) == 2 and version_numbers(index)[-1] == 2  # one version for the one change
    _same(ReferenceIndex(index), ReferenceIndex(sets["whole"]))


@pytest.mark.parametrize("phase", ["rows", "publication", "current"])
def test_an_add_killed_at_a_phase_leaves_its_lock_to_be_taken_over(
    phase: str, sets: dict[str, Path], tmp_path: Path
) -> None:
    index = tmp_path / "index"
    shutil.copytree(sets["base"], index)
    add = ("index", "add", "--index", str(index), "--images", str(sets["B"]))
    _killed(_cli(*add, phase=phase))
    assert verify_files(index) == [] and current_version(index) == (2 if phase == "current" else 1)
    assert (index / LOCK_FILE).exists()  # the dead writer's lock, left behind
    rc = _cli(*add)
    assert rc.returncode == 0, rc.stderr
    assert "took over the writer lock of add" in rc.stderr
    assert not (index / LOCK_FILE).exists()
    assert current_version(index) == 2 and version_numbers(index)[-1] == 2
    _same(ReferenceIndex(index), ReferenceIndex(sets["whole"]))


@pytest.mark.parametrize("phase", ["rows", "statistics", "files", "publication", "current"])
def test_a_build_into_an_index_failed_at_each_phase_completes_when_run_again(
    phase: str, sets: dict[str, Path], tmp_path: Path
) -> None:
    index = tmp_path / "index"
    shutil.copytree(sets["base"], index)
    build = ("index", "build", "--images", str(sets["AB"]), "--segmenter", str(sets["net"]), "--out", str(index))
    _main(*build, phase=phase)
    assert verify_files(index) == [] and current_version(index) == (2 if phase == "current" else 1)
    assert _main(*build) == 0
    assert verify_files(index) == [] and current_version(index) >= 2
    _same(ReferenceIndex(index), ReferenceIndex(sets["whole"]))


@pytest.mark.parametrize("phase", ["rows", "statistics", "calibration", "files", "publication", "current"])
def test_a_remove_and_a_calibration_failed_at_each_phase_leave_a_verified_current(
    phase: str, sets: dict[str, Path], tmp_path: Path
) -> None:
    index = tmp_path / "index"
    shutil.copytree(sets["whole"], index)
    remove = ("index", "remove", "--index", str(index), "--places", "placeX")
    _main(*remove, phase=phase)
    assert verify_files(index) == [] and current_version(index) == (2 if phase == "current" else 1)
    assert _main(*remove) == 0
    _same(ReferenceIndex(index), ReferenceIndex(sets["base"]))
    before = current_version(index)
    calibrate = ("index", "calibrate", "--index", str(index), "--geometry", "24x96")
    if phase in ("rows", "statistics"):  # phases a calibration does not pass through
        assert _main(*calibrate) == 0
    else:
        _main(*calibrate, phase=phase)
        assert verify_files(index) == []
        switched = phase == "current"
        assert current_version(index) == before + switched
        assert bool(ReferenceIndex(index).camera_calibration) == switched
        assert _main(*calibrate) == 0
    assert ReferenceIndex(index).camera_calibration["image_size"] == [24, 96]  # type: ignore[index]

"""Shared fixtures: where the research assets are (tests that need them skip with a reason where absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def assets_dir() -> Path | None:
    """$SIMPLACE_ASSETS_DIR, else ../shared/assets beside the checkout."""
    env = os.environ.get("SIMPLACE_ASSETS_DIR")
    cand = Path(env) if env else REPO.parent / "shared" / "assets"
    return cand if (cand / "camvid").is_dir() and (cand / "weights").is_dir() else None


ASSETS = assets_dir()
needs_assets = pytest.mark.skipif(
    ASSETS is None,
    reason="research assets absent: set SIMPLACE_ASSETS_DIR to a folder with camvid/ and weights/ "
    "(CI has ../shared/assets)",
)


@pytest.fixture(scope="session", autouse=True)
def _own_weights_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The weights and ONNX export caches of this test session (and of the servers it starts), not the user's."""
    os.environ["SIMPLACE_CACHE_DIR"] = str(tmp_path_factory.mktemp("weights-cache"))
    os.environ["SIMPLACE_EXPORT_DIR"] = str(tmp_path_factory.mktemp("export-cache"))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test that needs the assets (through the ``assets`` fixture) ``assets``: ``-m "not assets"``
    runs the rest, which is what a fresh clone without ../shared runs anyway."""
    for item in items:
        if "assets" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.assets)


@pytest.fixture(scope="session")
def assets() -> Path:
    if ASSETS is None:
        pytest.skip("research assets absent (set SIMPLACE_ASSETS_DIR)")
    return ASSETS


@pytest.fixture(scope="session")
def weights_dir(assets: Path) -> Path:
    return assets / "weights"


@pytest.fixture(scope="session")
def camvid(assets: Path) -> Path:
    return assets / "camvid"


#: The network of the small real index the tests share (the smallest built-in one).
REAL_SEG = "espnetv2-s0.5-cityscapes"


@pytest.fixture(scope="session")
def real_refs(tmp_path_factory: pytest.TempPathFactory, camvid: Path) -> Path:
    """20 CamVid training frames from two drives (places), linked into one folder."""
    from tests.helpers import link_frames

    root = tmp_path_factory.mktemp("refs20")
    link_frames(camvid, root, "0006R0_*.png", 12)
    link_frames(camvid, root, "0016E5_*.png", 8)
    return root


@pytest.fixture(scope="session")
def real_index(tmp_path_factory: pytest.TempPathFactory, real_refs: Path, weights_dir: Path) -> Path:
    """An index of ``real_refs`` by ``REAL_SEG`` with the thumbnail descriptor."""
    from index_builder.build import build_index

    out = tmp_path_factory.mktemp("idx") / "index"
    build_index(real_refs, out, REAL_SEG, "thumbnail", weights_dir=weights_dir, batch_size=4, progress=False)
    return out

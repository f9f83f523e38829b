"""Files are only loaded with safe loaders: a weight file or an index array that carries code is refused."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from app.models import registry
from app.models.weights import WeightsError
from app.store.format import StoreError, resolve_index, sha256_file
from app.store.reader import ReferenceIndex
from index_builder.build import build_index
from tests.helpers import synthetic_torchscript, write_scenes
from tests.reliability.report import RESULTS, record

MARK = Path("/tmp/simplace-pwned")


class Exploit:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {MARK}",))


def _note(case: str, outcome: str) -> None:
    cases = RESULTS.setdefault("security: unsafe files", {})
    cases[case] = outcome
    record("security: unsafe files", cases)


def test_a_pickled_exploit_as_weights_is_refused(tmp_path: Path) -> None:
    MARK.unlink(missing_ok=True)
    folder = tmp_path / "w"
    folder.mkdir()
    # an entry without a pinned hash, so the file reaches the loader (a pinned one fails its hash first)
    torch.save({"x": Exploit()}, folder / "espnetv2_s1.0_cityscapes20_1024x512.pth")
    with pytest.raises(WeightsError, match="could not be read"):
        registry.get_segmenter("espnetv2-s1.0-cityscapes", folder)
    assert not MARK.exists()
    _note("pickled os.system in a weight file", "refused by torch.load(weights_only=True); nothing ran")


def test_an_object_array_in_an_index_is_refused_even_with_a_matching_manifest(tmp_path: Path) -> None:
    MARK.unlink(missing_ok=True)
    refs = write_scenes(tmp_path / "refs", 4, "placeA", 0)
    write_scenes(refs, 4, "placeB", 50)
    index = build_index(refs, tmp_path / "idx", str(synthetic_torchscript(tmp_path / "net")), progress=False)
    index = resolve_index(index)  # the version folder, whose files are read
    # an attacker with write access replaces an array AND fixes its checksum in the manifest
    bad = np.empty(8, dtype=object)
    bad[:] = [Exploit()] * 8
    with (index / "coverage.npy").open("wb") as f:
        np.lib.format.write_array(f, bad, allow_pickle=True)
    m = json.loads((index / "manifest.json").read_text())
    m["files"]["coverage.npy"] = sha256_file(index / "coverage.npy")
    (index / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreError, match=r"coverage\.npy: unreadable"):
        ReferenceIndex(index)
    assert not MARK.exists()
    _note("object (pickle) array in an index, checksum forged", "refused by np.load(allow_pickle=False); nothing ran")

"""COCO RLE mask encoding: hand-checked strings and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.api import rle


def test_hand_encoded_examples() -> None:
    # column [0, 1, 1, 0] -> runs 1, 2, 1 -> "1", "2", "1"
    assert rle.encode(np.array([[0], [1], [1], [0]], bool)) == {"size": [4, 1], "counts": "121"}
    # a mask starting with ones gets a leading zero-length run
    assert rle.encode(np.array([[1, 1]], bool))["counts"] == "02"
    # a count of 40 needs two 5-bit groups: 40 = 0b01000 + (1 << 5) -> chr(8|32 + 48) chr(1 + 48) = "X1"
    assert rle.encode(np.zeros((40, 1), bool))["counts"] == "X1"
    # from the fourth count on, the difference to the count two back: runs 1, 10, 1, 2 -> 2 - 10 = -8,
    # one group 0b11000 (sign bit set, the rest is all ones): chr(24 + 48) = "H"
    m = np.zeros((14, 1), bool)
    m[1:11] = m[12:14] = True
    assert rle.encode(m)["counts"] == "1:1H"


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.bool_, st.tuples(st.integers(1, 40), st.integers(1, 40))))
def test_round_trip(mask: np.ndarray) -> None:
    enc = rle.encode(mask)
    assert enc["size"] == list(mask.shape)
    np.testing.assert_array_equal(rle.decode(enc), mask)


# COCO's own implementation is the oracle: a client decoding with it must get the mask we meant.
coco = pytest.importorskip("pycocotools.mask", reason="pycocotools (the dev extra) is the independent decoder")

#: Two rows, three columns, no symmetry: row-major and column-major runs differ, as do the transposes.
ASYMMETRIC = np.array([[1, 1, 0], [0, 1, 1]], dtype=bool)


def _coco_decode(enc: dict[str, object]) -> np.ndarray:
    return coco.decode({"size": enc["size"], "counts": str(enc["counts"]).encode()}).astype(bool)


def test_coco_decodes_our_mask_as_sent() -> None:
    enc = rle.encode(ASYMMETRIC)
    # column-major runs: column 0 is (1, 0), column 1 is (1, 1), column 2 is (0, 1) -> 0 1 1 2 1 1
    assert enc == {
        "size": [2, 3],
        "counts": coco.encode(np.asfortranarray(ASYMMETRIC.astype(np.uint8)))["counts"].decode(),
    }
    np.testing.assert_array_equal(_coco_decode(enc), ASYMMETRIC)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.bool_, st.tuples(st.integers(1, 30), st.integers(1, 30))))
def test_coco_agrees_both_ways(mask: np.ndarray) -> None:
    np.testing.assert_array_equal(_coco_decode(rle.encode(mask)), mask)
    theirs = coco.encode(np.asfortranarray(mask.astype(np.uint8)))
    np.testing.assert_array_equal(rle.decode({"size": theirs["size"], "counts": theirs["counts"].decode()}), mask)


def test_any_mask_dtype_encodes_as_its_truth_and_decodes_to_bool() -> None:
    # a 0/255 uint8 mask (as read from a PNG) means the same as its bool mask
    encoded = rle.encode(ASYMMETRIC.astype(np.uint8) * 255)
    assert encoded == rle.encode(ASYMMETRIC)
    out = rle.decode(encoded)
    assert out.dtype == np.bool_ and out.shape == (2, 3)


def test_counts_that_do_not_cover_the_size_are_refused() -> None:
    with pytest.raises(ValueError, match=r"RLE counts cover 5 pixels, the size 2x3 has 6"):
        rle.decode({"size": [2, 3], "counts": "05"})

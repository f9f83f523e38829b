"""Frames of other cameras: the working scale, the reference window, and the evaluation's simulated cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.core.checks import CoreInputError
from app.core.geometry import aspect_window, fit_reference, query_part, same_geometry, whole_cells, window_fractions
from app.evaluation.cameras import CAMERAS, CameraError, apply_camera
from app.models.descriptors import EncoderGridDescriptor, ThumbnailDescriptor
from app.models.registry import ENTRIES
from app.models.segmenter import ModelError, Preprocessing

CAMVID = (360, 480)
V2 = ENTRIES["espnetv2-s2.0-cityscapes"].preprocessing
V1 = ENTRIES["espnet-camvid"].preprocessing


@pytest.mark.parametrize(
    ("pre", "size", "expected"),
    [
        (V2, CAMVID, (352, 480)),  # CamVid: the input the network's accuracy was measured at
        (V2, (375, 1242), (352, 1152)),  # a wide automotive camera, at its own aspect (not squeezed to 4:3)
        (V2, (180, 240), (352, 480)),  # half and double resolution: the same working scale
        (V2, (720, 960), (352, 480)),
        (V2, (480, 360), (480, 352)),  # portrait: the shorter side is the width
        (V1, CAMVID, CAMVID),  # ESPNet runs CamVid at its own size, as it was trained
        (V1, (375, 1242), (360, 1192)),
    ],
)
def test_built_in_networks_run_at_the_frames_aspect_and_their_working_scale(
    pre: Preprocessing, size: tuple[int, int], expected: tuple[int, int]
) -> None:
    assert pre.input_size(*size) == expected
    h, w = expected
    assert h % pre.stride == 0 and w % pre.stride == 0
    # the aspect is kept to within half a stride per side
    assert abs(w / h - size[1] / size[0]) <= (pre.stride / 2) / min(h, w) * (size[1] / size[0]) + 1e-9


def test_short_side_resamples_in_and_back_and_keeps_camvid_input_as_before() -> None:
    img = np.random.default_rng(0).integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    x = V2.to_tensor([img])
    assert tuple(x.shape) == (1, 3, 352, 1152)
    assert tuple(V2.restore(torch.zeros(1, 20, 352, 1152), 375, 1242).shape) == (1, 20, 375, 1242)
    fixed = Preprocessing(mean=V2.mean, std=V2.std, resize_to=(352, 480))  # the old fixed 480x352 resize
    cam = img[:360, :480]
    assert torch.equal(V2.to_tensor([cam]), fixed.to_tensor([cam]))


def test_short_side_is_a_setting_and_refused_where_it_cannot_apply() -> None:
    assert V2.with_short_side(None) is V2
    assert V2.with_short_side(384).input_size(375, 1242) == (384, 1280)
    with pytest.raises(ModelError, match="fixed"):
        Preprocessing(mean=V2.mean, std=V2.std, resize_to=(352, 480)).with_short_side(352)
    with pytest.raises(ModelError, match="short_side"):
        Preprocessing(mean=V2.mean, std=V2.std, resize_to=(352, 480), short_side=352)
    with pytest.raises(ModelError, match="short_side"):
        Preprocessing(mean=V2.mean, std=V2.std, short_side=16)  # below the stride


@pytest.mark.parametrize(
    ("query", "window"),
    [
        ((360, 480), (slice(0, 45), slice(0, 60))),  # the references' own aspect: the whole grid
        ((180, 240), (slice(0, 45), slice(0, 60))),
        ((145, 480), (slice(13, 31), slice(0, 60))),  # 3.3:1: the middle 18 of 45 rows
        ((480, 360), (slice(0, 45), slice(13, 47))),  # portrait: the middle 34 of 60 columns
    ],
)
def test_a_reference_is_laid_onto_another_aspect_by_its_centred_window(
    query: tuple[int, int], window: tuple[slice, slice]
) -> None:
    assert aspect_window((45, 60), 480 / 360, query) == window
    full = window == (slice(0, 45), slice(0, 60))
    assert same_geometry((45, 60), 480 / 360, query) is full
    logits = np.arange(2 * 45 * 60, dtype=np.float32).reshape(2, 45, 60)
    np.testing.assert_array_equal(fit_reference(logits, 480 / 360, query, "crop"), logits[:, window[0], window[1]])
    assert fit_reference(logits, 480 / 360, query, "stretch") is logits


def test_geometry_is_the_same_to_within_one_stored_row() -> None:
    # a 1242x375 camera's own references (grid 46 x 155 from integer division) match its frames exactly
    assert same_geometry((46, 155), 1242 / 375, (375, 1242))
    assert same_geometry((45, 60), 480 / 360, (359, 480))  # a row less: still the references' camera
    assert not same_geometry((45, 60), 480 / 360, (340, 480))  # 4.7 % wider: a row and more of the grid is cut
    with pytest.raises(CoreInputError, match="fit must be one of"):
        fit_reference(np.zeros((1, 4, 4)), 1.0, (4, 4), "squash")  # type: ignore[arg-type]
    with pytest.raises(CoreInputError, match="positive"):
        aspect_window((0, 4), 1.0, (4, 4))


def test_simulated_cameras_change_image_and_label_together() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (360, 480, 3), dtype=np.uint8)
    label = np.repeat(np.arange(360, dtype=np.int64)[:, None] % 12, 480, axis=1)  # each row its own class
    label[:, :240] += 12  # and the left half apart from the right
    shapes = {name: apply_camera(img, label, name)[1].shape for name in CAMERAS}
    assert shapes == {"none": (360, 480), "wide": (145, 480), "narrow": (360, 480), "half": (180, 240),
                      "double": (720, 960), "colour": (360, 480), "mirror": (360, 480)}  # fmt: skip
    wi, wl = apply_camera(img, label, "wide")
    np.testing.assert_array_equal(wl, label[107:252])
    np.testing.assert_array_equal(wi, img[107:252])
    mi, ml = apply_camera(img, label, "mirror")
    np.testing.assert_array_equal(ml[:, 0], label[:, -1])
    np.testing.assert_array_equal(mi[:, 0], img[:, -1])
    _, nl = apply_camera(img, label, "narrow")
    assert set(np.unique(nl)) <= set(np.unique(label[60:300, 80:400]))  # labels resized nearest, never mixed
    ci, cl = apply_camera(img, label, "colour")
    assert (
        cl is label
        and ci[..., 0].mean() > ci[..., 2].mean()
        and img[..., 0].mean() == pytest.approx(img[..., 2].mean(), abs=2)
    )
    with pytest.raises(CameraError, match="unknown camera 'fisheye'"):
        apply_camera(img, label, "fisheye")


@pytest.mark.parametrize(
    ("grid", "aspect", "query"),
    [((0, 4), 1.0, (4, 4)), ((4, 0), 1.0, (4, 4)), ((4, 4), 1.0, (0, 4)), ((4, 4), 1.0, (4, 0)), ((4, 4), 0.0, (4, 4))],
)
def test_every_size_and_the_aspect_must_be_positive(
    grid: tuple[int, int], aspect: float, query: tuple[int, int]
) -> None:
    # one argument wrong at a time: a guard that forgets one of them lets that case through
    with pytest.raises(CoreInputError, match="need positive sizes and aspect"):
        aspect_window(grid, aspect, query)


def test_the_window_keeps_at_least_one_row_or_column_and_takes_thin_grids() -> None:
    # a one-row grid and portrait references (aspect below 1) are valid
    assert aspect_window((1, 4), 4.0, (10, 40)) == (slice(0, 1), slice(0, 4))
    assert aspect_window((8, 4), 0.5, (80, 40)) == (slice(0, 8), slice(0, 4))
    # a query 100 times wider than tall sees round(10 / 100) = 0 rows of a square grid: one, the middle one
    assert aspect_window((10, 10), 1.0, (1, 100)) == (slice(4, 5), slice(0, 10))
    assert aspect_window((10, 10), 1.0, (100, 1)) == (slice(0, 10), slice(4, 5))


def test_a_descriptor_window_holds_the_layout_cells_wholly_inside_it() -> None:
    band = (0.3, 0.7, 0.0, 1.0)  # a wide camera's view of a 4:3 reference
    assert whole_cells(band, (6, 8)) == (slice(2, 4), slice(0, 8))  # the thumbnail's middle two patch rows
    assert whole_cells(band, (3, 4)) == (slice(1, 2), slice(0, 4))  # encoder-grid's middle row
    assert whole_cells((0.4, 0.6, 0.0, 1.0), (3, 4)) is None  # no cell wholly inside: nothing to window
    assert whole_cells((1 / 3, 2 / 3, 0.0, 1.0), (3, 4)) == (slice(1, 2), slice(0, 4))  # edges on the cells'
    assert whole_cells((0.0, 1.0, 0.1, 0.9), (6, 8)) == (slice(0, 6), slice(1, 8 - 1))  # a narrower view
    # the part of the query that shows those cells: the query shows rows 0.3..0.7 of the reference's frame
    np.testing.assert_allclose(
        query_part(band, (slice(2, 4), slice(0, 8)), (6, 8)), ((1 / 3 - 0.3) / 0.4, (2 / 3 - 0.3) / 0.4, 0, 1)
    )
    assert window_fractions((slice(4, 8), slice(0, 16)), (12, 16)) == (1 / 3, 2 / 3, 0.0, 1.0)
    # a narrower camera sees a column band: the same rules across the columns
    assert whole_cells((0.0, 1.0, 0.3, 0.7), (6, 8)) == (slice(0, 6), slice(3, 5))
    assert whole_cells((0.0, 1.0, 0.3, 0.4), (6, 8)) is None  # no column wholly inside
    np.testing.assert_allclose(
        query_part((0.0, 1.0, 0.1, 0.9), (slice(0, 6), slice(1, 7)), (6, 8)),
        (0.0, 1.0, (1 / 8 - 0.1) / 0.8, (7 / 8 - 0.1) / 0.8),
    )
    assert window_fractions((slice(0, 12), slice(2, 14)), (12, 16)) == (0.0, 1.0, 0.125, 0.875)


def _scene(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 6, w // 6, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(small, 6, 0), 6, 1))


def test_a_band_described_through_its_window_is_the_references_own_values_there() -> None:
    """A reference's own band, described through the window, equals the reference's stored values on the
    cells the band holds (a whole-frame description of the band does not)."""
    frame = _scene(288, 384)  # 4:3, six grey levels per thumbnail pixel
    band = np.ascontiguousarray(frame[96:192])  # rows 1/3..2/3: a 4:1 camera's view
    desc = ThumbnailDescriptor()
    ref = desc.describe(frame)
    part = desc.describe_window(band, (1 / 3, 2 / 3, 0.0, 1.0))
    assert part is not None
    values, mask = part
    assert mask.reshape(48, 64)[16:32].all() and mask.sum() == 16 * 64  # patch rows 2 and 3, whole
    assert np.all(values[~mask] == 0.0)
    np.testing.assert_allclose(values[mask], ref[mask] / np.linalg.norm(ref[mask]), atol=1e-5)
    assert float(desc.describe(band) @ ref) < 0.5  # squeezed onto a whole frame's layout it is another scene
    assert desc.describe_window(band, (0.45, 0.55, 0.0, 1.0)) is None  # no patch row wholly inside


def test_encoder_grid_features_through_a_window_are_the_references_cells() -> None:
    desc = EncoderGridDescriptor(segmenter=None, channels=5)  # type: ignore[arg-type]
    feats = torch.randn(1, 5, 6, 8, generator=torch.Generator().manual_seed(0))
    ref = desc.describe_batch([np.zeros((6, 8, 3), np.uint8)], feats)[0]
    part = desc.describe_window(np.zeros((2, 8, 3), np.uint8), (1 / 3, 2 / 3, 0.0, 1.0), feats[:, :, 2:4])
    assert part is not None
    values, mask = part
    assert mask.reshape(5, 3, 4)[:, 1].all() and mask.sum() == 5 * 4  # the middle row of cells, every channel
    np.testing.assert_allclose(values[mask], ref[mask] / np.linalg.norm(ref[mask]), atol=1e-6)

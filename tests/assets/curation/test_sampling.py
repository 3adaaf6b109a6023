"""Frame sampling (first and last tick included) and the tile / stream layouts of a judge request."""

from __future__ import annotations

import numpy as np
import pytest

from assets.curation.sampling import LAYOUTS, grid_shape, layout_images, sample_ticks, tile


def _frame(i: int, h: int = 4, w: int = 6) -> np.ndarray:
    """A frame whose every pixel encodes its index (never black, so empty cells stand out)."""
    f = np.zeros((h, w, 3), np.uint8)
    f[..., 0] = 10 + i
    f[..., 1] = 100 + i
    f[..., 2] = 200 - i
    return f


# -- sample_ticks ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n_ticks, n, expected",
    [
        (10, 4, [0, 3, 6, 9]),  # (T-1)/(n-1) = 3 exactly
        (10, 3, [0, 4, 9]),  # 4.5 floors to 4
        (10, 2, [0, 9]),
        (7, 7, [0, 1, 2, 3, 4, 5, 6]),  # n == T: every tick once
        (100, 6, [0, 19, 39, 59, 79, 99]),  # 19.8, 39.6, 59.4, 79.2 floor
        (3, 5, [0, 0, 1, 1, 2]),  # n > T: repeats
        (2, 4, [0, 0, 0, 1]),  # floor(1/3), floor(2/3) = 0
        (1, 3, [0, 0, 0]),  # T = 1: the only tick, repeated
        (1, 1, [0]),
    ],
)
def test_sample_ticks_values(n_ticks, n, expected):
    out = sample_ticks(n_ticks, n)
    assert out.tolist() == expected
    assert np.issubdtype(out.dtype, np.integer)


@pytest.mark.parametrize("n_ticks", [1, 2, 5, 100])
def test_one_frame_is_the_last_tick(n_ticks):
    assert sample_ticks(n_ticks, 1).tolist() == [n_ticks - 1]


def test_sample_ticks_matches_integer_formula_first_and_last_included():
    for T in range(1, 40):
        for n in range(2, 25):
            got = sample_ticks(T, n).tolist()
            assert got == [i * (T - 1) // (n - 1) for i in range(n)], (T, n)
            assert got[0] == 0 and got[-1] == T - 1
            assert got == sorted(got)
            assert len(got) == n


@pytest.mark.parametrize("n_ticks, n", [(0, 3), (-1, 3), (5, 0), (5, -2), (0, 0)])
def test_sample_ticks_invalid_inputs_raise(n_ticks, n):
    why = (
        f"an episode needs at least one tick, got {n_ticks}" if n_ticks < 1 else f"sample at least one frame, got n={n}"
    )
    with pytest.raises(ValueError, match=f"^{why}$"):
        sample_ticks(n_ticks, n)


# -- grid_shape -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n, shape",
    [(1, (1, 1)), (2, (1, 2)), (3, (2, 2)), (4, (2, 2)), (5, (2, 3)), (6, (2, 3)), (9, (3, 3)), (10, (3, 4))],
)
def test_grid_shape(n, shape):
    assert grid_shape(n) == shape
    rows, cols = shape
    assert rows * cols >= n
    assert (rows - 1) * cols < n  # no empty row


# -- tile -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 4, 5, 6, 9, 10])
def test_tile_places_frame_i_in_cell_row_major(n):
    h, w = 4, 6
    frames = [_frame(i, h, w) for i in range(n)]
    grid, (rows, cols) = tile(frames)
    assert (rows, cols) == grid_shape(n)
    assert grid.shape == (rows * h, cols * w, 3)
    assert grid.dtype == np.uint8
    for i in range(n):
        r, c = i // cols, i % cols
        np.testing.assert_array_equal(grid[r * h : (r + 1) * h, c * w : (c + 1) * w], frames[i])
    for j in range(n, rows * cols):  # empty cells are black
        r, c = j // cols, j % cols
        assert not grid[r * h : (r + 1) * h, c * w : (c + 1) * w].any()


def test_tile_five_frames_leaves_exactly_one_black_cell():
    grid, shape = tile([_frame(i) for i in range(5)])
    assert shape == (2, 3)
    np.testing.assert_array_equal(grid[4:8, 12:18], 0)
    np.testing.assert_array_equal(grid[4:8, 6:12], _frame(4))


def test_tile_drops_alpha_channel():
    rgba = np.dstack([_frame(0), np.full((4, 6), 255, np.uint8)])
    grid, _ = tile([rgba, rgba])
    assert grid.shape == (4, 12, 3)
    np.testing.assert_array_equal(grid[:, :6], _frame(0))


def test_tile_mismatched_sizes_raise():
    with pytest.raises(ValueError, match="share one size"):
        tile([_frame(0, 4, 6), _frame(1, 4, 7)])
    with pytest.raises(ValueError, match="share one size"):
        tile([_frame(0, 4, 6), _frame(1, 4, 6), _frame(2, 5, 6)])


def test_tile_no_frames_raises():
    with pytest.raises(ValueError, match="^no frames to tile$"):
        tile([])


# -- layout_images --------------------------------------------------------------------------------


def test_layouts_listed():
    assert set(LAYOUTS) == {"tile", "stream"}


def test_layout_images_tile_context():
    frames = [_frame(i, 4, 6) for i in range(5)]
    images, ctx = layout_images(frames, "tile")
    assert len(images) == 1
    assert images[0].shape == (8, 18, 3)
    assert ctx == {"n_frames": 5, "frame_size": [4, 6], "grid": [2, 3]}
    assert all(type(v) is int for v in ctx["frame_size"] + ctx["grid"])  # JSON-able plain ints


def test_layout_images_stream_context():
    frames = [_frame(i, 4, 6) for i in range(3)]
    images, ctx = layout_images(frames, "stream")
    assert ctx == {"n_frames": 3, "frame_size": [4, 6]}
    assert "grid" not in ctx
    assert len(images) == 3
    for a, b in zip(images, frames):
        np.testing.assert_array_equal(a, b)


def test_layout_images_single_frame_tile():
    images, ctx = layout_images([_frame(0)], "tile")
    assert ctx["grid"] == [1, 1]
    np.testing.assert_array_equal(images[0], _frame(0))


def test_layout_images_unknown_layout_raises():
    with pytest.raises(ValueError, match="unknown layout 'mosaic'"):
        layout_images([_frame(0)], "mosaic")

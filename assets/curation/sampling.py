"""Which frames a judge sees, and how they are laid out in the prompt.

Frames are sampled uniformly over the episode, first and last included:
``t_i = floor(i (T - 1) / (n - 1))`` for ``i = 0 .. n-1`` (n = 1 shows the last frame, where the
outcome is). ``tile`` puts them in one near-square grid image (one image per request, the cheap
layout for VLM servers); ``stream`` sends them one by one, in time order.
"""

from __future__ import annotations

import math

import numpy as np

LAYOUTS = ("tile", "stream")


def sample_ticks(n_ticks: int, n: int) -> np.ndarray:
    """The n sampled ticks of an episode of ``n_ticks`` ticks (repeats when n > n_ticks)."""
    if n_ticks < 1:
        raise ValueError(f"an episode needs at least one tick, got {n_ticks}")
    if n < 1:
        raise ValueError(f"sample at least one frame, got n={n}")
    if n == 1:
        return np.array([n_ticks - 1])
    return np.floor(np.arange(n) * (n_ticks - 1) / (n - 1)).astype(int)


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) of the tile grid: cols = ceil(sqrt(n)), rows as needed."""
    cols = max(1, math.ceil(math.sqrt(n)))
    return math.ceil(n / cols), cols


def tile(frames: list[np.ndarray]) -> tuple[np.ndarray, tuple[int, int]]:
    """One grid image of equally sized frames (row-major, time order; empty cells black)."""
    if not frames:
        raise ValueError("no frames to tile")
    h, w = frames[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in frames):
        raise ValueError("frames to tile must share one size")
    rows, cols = grid_shape(len(frames))
    grid = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, cols)
        grid[r * h : (r + 1) * h, c * w : (c + 1) * w] = f[..., :3]
    return grid, (rows, cols)


def layout_images(frames: list[np.ndarray], layout: str) -> tuple[list[np.ndarray], dict]:
    """The request's images and the layout facts its context carries."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout '{layout}'; one of {', '.join(LAYOUTS)}")
    h, w = frames[0].shape[:2]
    ctx = {"n_frames": len(frames), "frame_size": [int(h), int(w)]}
    if layout == "tile":
        grid, shape = tile(frames)
        return [grid], {**ctx, "grid": list(shape)}
    return list(frames), ctx

"""Fixed-length training windows as an index, not copies of frames.

A window starting at tick ``s`` of an episode of length ``T`` holds ``n_obs_steps`` of
observation history ``s - n_obs_steps + 1 .. s`` (indices before 0 repeat tick 0 and are
masked) and an action chunk ``s .. s + chunk_size - 1`` (steps past ``T - 1`` repeat the last
action and are masked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WindowConfig:
    n_obs_steps: int = 2
    chunk_size: int = 16
    stride: int = 1

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1 or self.chunk_size < 1 or self.stride < 1:
            raise ValueError(f"window sizes must be >= 1, got {self}")


def window_starts(n_ticks: int, cfg: WindowConfig) -> np.ndarray:
    return np.arange(0, n_ticks, cfg.stride, dtype=np.int64)


def window_indices(
    start: int, n_ticks: int, cfg: WindowConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(obs_idx, obs_mask, act_idx, act_mask) for one window; indices are clamped into the episode."""
    obs = np.arange(start - cfg.n_obs_steps + 1, start + 1)
    act = np.arange(start, start + cfg.chunk_size)
    return (np.clip(obs, 0, n_ticks - 1), obs >= 0, np.clip(act, 0, n_ticks - 1), act < n_ticks)


def gather(values: np.ndarray, idx: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Rows ``values[idx]`` with masked rows zeroed (so padding never leaks data)."""
    out = values[idx].copy()
    out[~mask] = 0.0
    return out

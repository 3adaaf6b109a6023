"""The benchmarks' one timing loop: untimed warm-up calls, then timed calls, best and median seconds.

``time_call`` times one function ``repeats`` times (or once per input of ``inputs``) after
``warmup`` untimed calls; ``time_rounds`` times several functions in interleaved rounds, so that
load from other work on a shared machine falls on all of them alike. Both give ``Timing``: the
seconds of every timed call, their minimum and their median.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Timing:
    """Wall-clock seconds of each timed call (``time.perf_counter``), in call order."""

    times_s: tuple[float, ...]

    @property
    def best_s(self) -> float:
        return min(self.times_s)

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s)


def _seconds(fn: Callable[..., object], *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def time_call(
    fn: Callable[..., object],
    repeats: int | None = None,
    *,
    warmup: int = 1,
    inputs: Sequence[tuple] | None = None,
) -> Timing:
    """Time ``fn`` after ``warmup`` untimed calls.

    Without ``inputs``: ``repeats`` timed calls of ``fn()``. With ``inputs``: one timed call
    ``fn(*args)`` per ``args`` in ``inputs``, in order (the warm-up calls use ``inputs[0]``), so
    that preparing the arguments is not timed; ``repeats`` is then ``len(inputs)`` or None.
    """
    if inputs is None:
        if repeats is None:
            raise ValueError("time_call needs repeats or inputs")
        inputs = [()] * repeats
    elif repeats is not None and repeats != len(inputs):
        raise ValueError(f"repeats={repeats} but {len(inputs)} inputs")
    for _ in range(warmup if inputs else 0):
        fn(*inputs[0])
    return Timing(tuple(_seconds(fn, *args) for args in inputs))


def time_rounds[K: Hashable](
    fns: Mapping[K, Callable[[], object]],
    rounds: int,
    *,
    rotate: bool = False,
    before: Callable[[], object] | None = None,
) -> dict[K, Timing]:
    """One timed call of each of ``fns`` per round, ``rounds`` rounds, no warm-up.

    The functions run in their order in ``fns``, or, with ``rotate``, that order rotated by one more
    place every round. ``before`` (e.g. a device synchronization) runs, untimed, before each call.
    """
    keys = list(fns)
    times: dict[K, list[float]] = {k: [] for k in keys}
    for r in range(rounds):
        order = keys[r % len(keys) :] + keys[: r % len(keys)] if rotate and keys else keys
        for k in order:
            if before is not None:
                before()
            times[k].append(_seconds(fns[k]))
    return {k: Timing(tuple(v)) for k, v in times.items()}

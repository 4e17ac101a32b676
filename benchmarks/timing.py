"""Interleaved timing shared by the benchmark scripts.

Every variant runs once per round, in a fresh (seeded) random order each round: drift and background load
on a shared machine, and whatever state one variant leaves for the next (allocator pools, caches after a
training step), hit every variant alike instead of always the one that comes next.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable


def timed(fn: Callable[[], object], sync: Callable[[], None] = lambda: None) -> Callable[[], float]:
    """``fn`` as a variant: wall seconds of one call, the device synchronised before and after."""

    def run() -> float:
        sync()
        start = time.perf_counter()
        fn()
        sync()
        return time.perf_counter() - start

    return run


def run_interleaved(
    variants: dict[str, Callable[[], float]], rounds: int, warmup: int, seed: int = 0
) -> dict[str, list[float]]:
    """Seconds per variant over ``rounds`` rounds (after ``warmup`` untimed ones).

    A variant returns the seconds it measured itself (see :func:`timed`), so it can keep set-up outside.
    """
    order = list(variants)
    rng = random.Random(seed)
    samples: dict[str, list[float]] = {name: [] for name in order}
    for r in range(warmup + rounds):
        rng.shuffle(order)
        for name in order:
            elapsed = variants[name]()
            if r >= warmup:
                samples[name].append(elapsed)
    return samples

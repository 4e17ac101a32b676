"""Intervals for success rates and paired differences between methods (95% by default)."""

from __future__ import annotations

import math
from collections.abc import Sequence

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) for n = 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n, got successes={successes}, n={n}.")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(a: Sequence[float], b: Sequence[float], z: float = Z95) -> tuple[float, float, float]:
    """Mean of ``a - b`` over paired units and its normal-approximation interval.

    ``a[i]`` and ``b[i]`` are the two methods' scores on the same evaluation episode (success averaged over
    training seeds and checkpoints), so episode difficulty cancels out of the difference.
    """
    if len(a) != len(b):
        raise ValueError(f"paired_difference: a and b must pair up, got {len(a)} and {len(b)} values.")
    n = len(a)
    if n == 0:
        raise ValueError("paired_difference: no paired values.")
    d = [x - y for x, y in zip(a, b, strict=True)]
    mean = sum(d) / n
    if n == 1:
        return mean, -1.0, 1.0
    var = sum((x - mean) ** 2 for x in d) / (n - 1)
    half = z * math.sqrt(var / n)
    return mean, mean - half, mean + half


def pearson(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Pearson correlation, None when undefined (fewer than 3 points or a constant input)."""
    pairs = [(a, b) for a, b in zip(x, y, strict=True) if math.isfinite(a) and math.isfinite(b)]
    if len(pairs) < 3:
        return None
    mx = sum(a for a, _ in pairs) / len(pairs)
    my = sum(b for _, b in pairs) / len(pairs)
    sxx = sum((a - mx) ** 2 for a, _ in pairs)
    syy = sum((b - my) ** 2 for _, b in pairs)
    if sxx == 0 or syy == 0:
        return None
    sxy = sum((a - mx) * (b - my) for a, b in pairs)
    return sxy / math.sqrt(sxx * syy)

"""Statistics of a closed-loop evaluation: the success rate's Wilson interval, policy latency."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from fastdp.rollout.runner import PolicyCall

Z_95 = 1.959963984540054  # standard normal quantile 0.975
LATENCY_SKIP_CALLS = 3  # first policy calls (allocation, lazy init) left out of the latency stats


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (0, 1) when n == 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)


def _percentiles(ms: Sequence[float]) -> dict[str, Any]:
    """p50/p95/mean/n of call times in milliseconds (None where there are none)."""
    values = np.array(ms, dtype=np.float64)
    if values.size == 0:
        return {"p50": None, "p95": None, "mean": None, "n": 0}
    return {
        "p50": float(np.percentile(values, 50)),
        "p95": float(np.percentile(values, 95)),
        "mean": float(values.mean()),
        "n": int(values.size),
    }


def latency_stats(
    calls: Sequence[PolicyCall], workers: int = 1, skip: int = LATENCY_SKIP_CALLS
) -> dict[str, Any]:
    """p50/p95/mean/n of the policy call alone after the first `skip` calls; also split into
    all-cold and all-warm calls (`cold`, `warm`), with the mean batch size."""
    kept = list(calls[skip:] if len(calls) > skip else calls)
    stats = _percentiles([c.ms for c in kept])
    stats["batched"] = workers > 1  # with several workers one call serves several envs
    stats["mean_batch"] = float(np.mean([c.batch for c in kept])) if kept else None
    stats["cold"] = _percentiles([c.ms for c in kept if c.n_warm == 0])
    stats["warm"] = _percentiles([c.ms for c in kept if c.n_warm == c.batch])
    return stats

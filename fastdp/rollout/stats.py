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


def action_smoothness(actions: Sequence[np.ndarray], chunk_starts: Sequence[int]) -> dict:
    """How smoothly an episode's executed actions change, each a mean Euclidean norm:

    `step_change`: |a_t - a_{t-1}| between consecutive steps of the same chunk;
    `boundary_jump`: the same across chunk boundaries (first action of a chunk minus the last
    one executed before it) — what a warm start is expected to shrink;
    `jerk`: |a_t - 2 a_{t-1} + a_{t-2}| over the whole episode. None where undefined.
    """
    if len(actions) < 2:
        return {"step_change": None, "boundary_jump": None, "jerk": None}
    a = np.asarray(actions, dtype=np.float64)  # (T, A)
    change = np.linalg.norm(np.diff(a, axis=0), axis=1)  # (T - 1,): change[i] is a[i+1] - a[i]
    boundary = np.zeros(len(change), dtype=bool)
    starts = [s for s in chunk_starts if 0 < s < len(a)]
    boundary[[s - 1 for s in starts]] = True

    def mean(x: np.ndarray) -> float | None:
        return float(x.mean()) if x.size else None

    jerk = np.linalg.norm(np.diff(a, n=2, axis=0), axis=1) if len(a) > 2 else np.zeros(0)
    return {
        "step_change": mean(change[~boundary]),
        "boundary_jump": mean(change[boundary]),
        "jerk": mean(jerk),
    }


def reward_progress(rewards: Sequence[float], share: float = 0.01) -> dict:
    """Where an episode stops making progress, from its per-step (shaped) rewards.

    `best_reward`: the highest step reward reached (Meta-World's shaped reward: 10 is the goal,
    its stages — reach, grasp, move — lie below); `stall_step`: the first step after which the
    best reward so far never again grows by more than `share` of `best_reward` (the step it
    stalls at; None for an empty episode).
    """
    if not len(rewards):
        return {"best_reward": None, "stall_step": None}
    best = np.maximum.accumulate(np.asarray(rewards, dtype=np.float64))  # (T,) running best
    top = float(best[-1])
    rises = np.flatnonzero(np.diff(best) > share * abs(top))  # best[i + 1] rose over best[i]
    return {"best_reward": top, "stall_step": int(rises[-1]) + 2 if rises.size else 1}


def mcnemar_exact(first: Sequence[bool], second: Sequence[bool]) -> dict:
    """Exact McNemar test on paired binary outcomes (the same episodes under two settings).

    Returns `first_only` / `second_only` (discordant pairs) and the two-sided p-value: twice the
    binomial(first_only + second_only, 1/2) tail of the smaller count, capped at 1.
    """
    if len(first) != len(second):
        raise ValueError(f"paired outcomes need equal lengths, got {len(first)} and {len(second)}")
    first_only = sum(bool(a) and not bool(b) for a, b in zip(first, second, strict=True))
    second_only = sum(bool(b) and not bool(a) for a, b in zip(first, second, strict=True))
    n, k = first_only + second_only, min(first_only, second_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n if n else 1.0
    return {"first_only": first_only, "second_only": second_only, "p_value": min(1.0, 2 * tail)}

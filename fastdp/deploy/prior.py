"""The warm-start prior: the action chunk the denoiser starts from instead of pure noise.

One rule, in numpy, for every runtime: the eval runner (`fastdp.rollout.runner`), `OnnxPolicy.act`
and, through them, the torch policy. Both kinds are (T_p, A) in environment units:

- `history`: the last T_p actions executed, front-padded with the earliest of them;
- `plan`: what is left of the previous chunk after the actions executed from it, its last action
  repeated to length T_p (the previous chunk's last action alone when all of it was executed).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

WARMUP_PRIORS = ("history", "plan")


def warm_start_prior(
    kind: str,
    executed: Sequence[np.ndarray],
    last_chunk: np.ndarray | None,
    last_chunk_executed: int,
    horizon: int,
) -> np.ndarray | None:
    """The prior (T_p, A) for the next chunk, or None (cold) before the first chunk was executed.

    Args:
        kind: "history" or "plan".
        executed: every action executed so far in the episode, each (A,).
        last_chunk: the previous chunk (T_p, A), None before the first.
        last_chunk_executed: how many actions of `last_chunk` were executed.
        horizon: T_p.
    """
    if kind not in WARMUP_PRIORS:
        raise ValueError(f"unknown warm-start prior {kind!r}; expected 'history' or 'plan'")
    if last_chunk is None or not len(executed):
        return None
    if kind == "history":
        past = np.stack(list(executed[-horizon:]))  # (<= T_p, A)
        pad = np.repeat(past[:1], horizon - len(past), axis=0)
        return np.concatenate([pad, past], axis=0)
    rest = last_chunk[last_chunk_executed:]
    if len(rest) == 0:
        rest = last_chunk[-1:]
    pad = np.repeat(rest[-1:], horizon - len(rest), axis=0)
    return np.concatenate([rest, pad], axis=0)

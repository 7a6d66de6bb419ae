"""Training: `train()` (the loop, `loop`), `TrainConfig` (`config`), and what the loop uses — the
set-up checks (`setup`), one optimisation step (`step`), EMA (`ema`), the run directory (`run_io`),
RNG state (`rng`), DDP (`ddp`), evaluation while training (`evaluation`), plots (`plots`) and what
a run prints (`display`).

May import fastdp.data, fastdp.policy, fastdp.rollout (evaluation during training) and fastdp.envs.
Importing the package itself is cheap (no torch): `train` and `TrainConfig` load on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fastdp.training.config import TrainConfig
    from fastdp.training.loop import TrainResult, train

__all__ = ["TrainConfig", "TrainResult", "train"]


def __getattr__(name: str):
    if name == "TrainConfig":
        from fastdp.training.config import TrainConfig

        return TrainConfig
    if name in ("train", "TrainResult"):
        from fastdp.training import loop

        return getattr(loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

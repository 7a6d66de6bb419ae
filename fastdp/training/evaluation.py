"""What training measures of its EMA policy: closed-loop rollouts and the validation loss.

Both run in a forked RNG, so measuring leaves the training stream (and a resume) untouched.
"""

from __future__ import annotations

import numpy as np
import torch

from fastdp.training.config import TrainConfig
from fastdp.training.rng import fork_rng
from fastdp.training.step import to_device


def rollouts(ema_policy, task: str, config: TrainConfig, env_kwargs: dict, device) -> dict:
    """`config.eval_episodes` episodes of `task` (fastdp.rollout.evaluate's summary)."""
    from fastdp.policy import TorchChunkPolicy
    from fastdp.rollout.evaluate import evaluate

    runner = TorchChunkPolicy(ema_policy, device=str(device))
    with fork_rng(device):
        return evaluate(
            runner,
            task,
            episodes=config.eval_episodes,
            seed=config.eval_seed,
            workers=config.eval_workers,
            env_kwargs=env_kwargs,
            progress=False,
        )


@torch.no_grad()
def validation_loss(ema_policy, val_set, batch_size: int, device) -> float:
    """The mean diffusion loss over the held-out episodes, with the same noise every time."""
    losses, counts = [], []
    with fork_rng(device):
        torch.manual_seed(0)  # the same noise every time, so val losses compare across epochs
        for start in range(0, len(val_set), batch_size):
            idx = np.arange(start, min(start + batch_size, len(val_set)))
            loss = ema_policy.compute_loss(to_device(val_set.get_batch(idx), device))
            losses.append(float(loss))
            counts.append(len(idx))
    return float(np.average(losses, weights=counts))

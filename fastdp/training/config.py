"""`TrainConfig`: every training hyper-parameter, validated; saved as `config.json["train"]`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fastdp.errors import FastDPError
from fastdp.policy.config import config_from_dict
from fastdp.training.loggers import LOGGERS

# TrainConfig fields a resumed run must keep (they define the optimisation it continues).
RESUME_LOCKED = ("batch_size", "lr", "betas", "weight_decay", "lr_warmup_steps", "ema_power")
RESUME_LOCKED += ("ema_max_decay", "seed", "val_ratio", "consecutive_windows")
RESUME_LOCKED += ("max_train_episodes",)


@dataclass(frozen=True)
class TrainConfig:
    """Every training hyper-parameter (DP3's values by default); `config.json["train"]`."""

    epochs: int = 3000
    batch_size: int = 128  # per process under torchrun
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    lr_warmup_steps: int = 500  # linear warm-up, then cosine decay to 0 over the planned run
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0
    # batches of runs of this many neighbouring windows, which share frames the encoder runs once
    # (fastdp.training.loop.epoch_shard); 1: every window drawn on its own, as DP3 does
    consecutive_windows: int = 1
    val_ratio: float = 0.0  # share of episodes held out for the validation loss
    # train on this many of the dataset's training episodes (a seeded choice; DP3's
    # max_train_episodes); None: all of them
    max_train_episodes: int | None = None
    checkpoint_every: int = 50  # epochs; `latest` follows, `final` is written at the end
    eval_every: int = 0  # epochs between rollouts of the EMA policy (0: no evaluation)
    eval_episodes: int = 20
    eval_seed: int = 100_000  # env seeds eval_seed + j: away from the seeds demos are collected on
    eval_workers: int = 1
    env: str | None = None  # task to evaluate on; None: the dataset's `task` attribute
    max_minutes: float | None = None  # stop after the epoch in which this budget runs out
    budget_minutes: float | None = None  # plan the run (epochs, LR schedule) to this time
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int | None = None  # torch.set_num_threads while training; None: torch's default
    logger: str = "none"  # none | tensorboard | wandb (fastdp.training.loggers); absent in old runs

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "checkpoint_every", "eval_episodes", "eval_workers",
                     "consecutive_windows"):  # fmt: skip
            if int(getattr(self, name)) < 1:
                raise FastDPError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.eval_every < 0 or self.lr_warmup_steps < 0 or self.lr <= 0:
            raise FastDPError("eval_every and lr_warmup_steps must be >= 0 and lr > 0")
        if self.logger not in LOGGERS:
            raise FastDPError(f"logger must be one of {', '.join(LOGGERS)}, not {self.logger!r}")
        if self.max_train_episodes is not None and int(self.max_train_episodes) < 1:
            raise FastDPError(
                f"max_train_episodes must be at least 1, got {self.max_train_episodes}"
            )
        for name in ("max_minutes", "budget_minutes"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise FastDPError(f"{name} must be positive, got {value}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        return config_from_dict(cls, data, "train")

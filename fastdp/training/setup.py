"""Helpers of `train()`: set-up checks, evaluation, validation loss and DDP collectives."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.distributed as dist

from fastdp.errors import FastDPError
from fastdp.policy.config import PolicyConfig
from fastdp.training import run_io

if TYPE_CHECKING:
    from fastdp.training.train import TrainConfig

# TrainConfig fields a resumed run must keep (they define the optimisation it continues).
RESUME_LOCKED = ("batch_size", "lr", "betas", "weight_decay", "lr_warmup_steps", "ema_power")
RESUME_LOCKED += ("ema_max_decay", "seed", "val_ratio")


def policy_config_for_dataset(fields: dict, shapes: dict) -> PolicyConfig:
    """PolicyConfig from `fields` with the shapes filled in from the dataset's `shapes`.

    FastDPError where a given shape disagrees with the dataset.
    """
    found = {
        "action_dim": shapes["action"][0],
        "agent_pos_dim": shapes["agent_pos"][0],
        "num_points": shapes["point_cloud"][0],
        "point_dim": shapes["point_cloud"][1],
    }
    fields = dict(fields)
    for name, value in found.items():
        if fields.get(name) is not None and int(fields[name]) != int(value):
            raise FastDPError(
                f"the config says {name}={fields[name]} but the dataset gives {value}: "
                "it was made for another task or observation setting"
            )
        fields[name] = int(value)
    return PolicyConfig.from_dict(fields)


# --------------------------------------------------------------------------- set-up helpers


def resolve_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise FastDPError("--device cuda but torch sees no CUDA device")
        return torch.device(name if ":" in name else f"cuda:{local_rank}")
    if name != "cpu":
        raise FastDPError(f"--device must be auto, cpu or cuda, not {name!r}")
    return torch.device("cpu")


def open_dataset(path: Path, fields: dict, config: TrainConfig):
    """(train split, val split or None, PolicyConfig fitted to the dataset's shapes)."""
    from fastdp.data.dataset import PointCloudDataset
    from fastdp.policy.policy import validate_config

    if not path.exists():
        raise FastDPError(f"no dataset at {path}")
    defaults = PolicyConfig()
    train_set = PointCloudDataset(
        path,
        n_obs_steps=fields.get("n_obs_steps", defaults.n_obs_steps),
        horizon=fields.get("horizon", defaults.horizon),
        val_ratio=config.val_ratio,
        seed=config.seed,
        num_points=fields.get("num_points"),  # fewer than stored: farthest point subsampling
        use_rgb=bool(fields.get("use_rgb", False)),
    )
    if len(train_set) == 0:
        raise FastDPError(f"{path} has no training samples")
    val_set = train_set.get_validation_dataset() if config.val_ratio > 0 else None
    policy_config = policy_config_for_dataset(fields, train_set.shapes)
    validate_config(policy_config)  # before anything is written
    return train_set, val_set, policy_config


def check_run_dir(run_dir: Path, resume: bool, overwrite: bool, policy_config, config) -> None:
    if resume:
        if not (run_dir / "config.json").is_file() or not (run_dir / "checkpoints/latest").exists():
            raise FastDPError(f"nothing to resume: {run_dir} has no checkpoints/latest")
        saved = json.loads((run_dir / "config.json").read_text())
        given = {"policy": policy_config.to_dict(), "train": config.to_dict()}
        for section in ("policy", "train"):
            for name, old in saved.get(section, {}).items():
                if section == "train" and name not in RESUME_LOCKED:
                    continue
                new = given[section].get(name)
                if (list(new) if isinstance(new, tuple) else new) != old:
                    raise FastDPError(
                        f"--resume: {name} is {new!r} here but {old!r} in {run_dir}/config.json;"
                        " a resumed run keeps its model and optimisation settings"
                    )
    elif run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise FastDPError(f"{run_dir} exists; pass --resume to continue it or --overwrite")
        if not ((run_dir / "config.json").exists() or (run_dir / "checkpoints").exists()):
            raise FastDPError(f"{run_dir} is not a fastdp run directory; refusing to overwrite it")


def eval_setup(config: TrainConfig, train_set, policy_config: PolicyConfig):
    """(task id or None, make_env kwargs); checks the task's env fits the policy when evaluating."""
    task = config.env or train_set.attrs.get("task")
    if config.eval_every <= 0:
        return task, {}
    if not task:
        raise FastDPError(f"{train_set.path} names no task; pass --env to evaluate while training")
    from fastdp.rollout.evaluate import check_env_fits

    env_kwargs = check_env_fits(policy_config.to_dict(), task)
    camera = train_set.attrs.get("camera")
    if isinstance(camera, str) and camera:
        env_kwargs["camera"] = camera
    return task, env_kwargs


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def to_device(batch, device: torch.device):
    if isinstance(batch, dict):
        return {key: to_device(value, device) for key, value in batch.items()}
    return batch.to(device, non_blocking=True)


class LossModule(torch.nn.Module):
    """`forward(batch) = policy.compute_loss(batch)`, so that DDP sees the loss as its forward."""

    def __init__(self, policy: torch.nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict) -> torch.Tensor:
        return self.policy.compute_loss(batch)


# --------------------------------------------------------------------------- DDP helpers


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()


def mean_over_ranks(value: torch.Tensor, world: int) -> float:
    if world > 1:
        value = value.clone()
        dist.all_reduce(value)
        value /= world
    return float(value)


def rank0_decides(flag: bool, world: int) -> bool:
    if world > 1:
        holder = [flag]
        dist.broadcast_object_list(holder, src=0)
        flag = holder[0]
    return bool(flag)


def gather_rng(world: int, rank: int) -> list[dict]:
    """Every rank's RNG state, gathered on rank 0 (others get [])."""
    state = run_io.capture_rng_state()
    if world == 1:
        return [state]
    states = [None] * world if rank == 0 else None
    dist.gather_object(state, states, dst=0)
    return states or []


# --------------------------------------------------------------------------- evaluation


def fork_rng(device: torch.device):
    return torch.random.fork_rng(devices=[device] if device.type == "cuda" else [])


def evaluate(ema_policy, task: str, config: TrainConfig, env_kwargs: dict, device) -> dict:
    from fastdp.policy import TorchChunkPolicy
    from fastdp.rollout.evaluate import evaluate

    runner = TorchChunkPolicy(ema_policy, device=str(device))
    with fork_rng(device):  # rollouts leave the training RNG stream untouched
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
    losses, counts = [], []
    with fork_rng(device):
        torch.manual_seed(0)  # the same noise every time, so val losses compare across epochs
        for start in range(0, len(val_set), batch_size):
            idx = np.arange(start, min(start + batch_size, len(val_set)))
            loss = ema_policy.compute_loss(to_device(val_set.get_batch(idx), device))
            losses.append(float(loss))
            counts.append(len(idx))
    return float(np.average(losses, weights=counts))

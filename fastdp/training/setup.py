"""What `train()` settles before its first step: the configs, the device and torch's settings, the
dataset and the policy's shapes, and the checks of the run directory and the evaluation task."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from fastdp.errors import FastDPError
from fastdp.policy.config import PolicyConfig
from fastdp.training.config import RESUME_LOCKED, TrainConfig
from fastdp.training.run_io import RunDir


def configs_for_run(
    run: RunDir, resume: bool, policy_config: PolicyConfig | dict | None, config: TrainConfig | None
) -> tuple[dict, TrainConfig]:
    """(policy fields, TrainConfig): those given; resuming, what is not given is what the run
    was trained with; otherwise the defaults."""
    saved = run.read_config() if resume else None
    if saved is not None:
        policy_config = saved["policy"] if policy_config is None else policy_config
        config = TrainConfig.from_dict(saved["train"]) if config is None else config
    if isinstance(policy_config, PolicyConfig):
        return policy_config.to_dict(), config or TrainConfig()
    return dict(policy_config or {}), config or TrainConfig()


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


@contextmanager
def torch_settings(device: torch.device, threads: int | None) -> Iterator[None]:
    """torch's process-wide settings for training (`threads`, denormals flushed on CPU), put
    back as they were on exit."""
    previous_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    # Adam's second moments of weights with tiny gradients underflow into denormal floats, and
    # CPU arithmetic on those is slow (sqrt of 1M denormals: 8.7 ms vs 0.5 ms on this 2-core VM,
    # and whole AdamW steps were seen 10x slower); flush them to zero.
    flushing = device.type == "cpu" and torch.set_flush_denormal(True)
    heap = device.type == "cpu" and _glibc_heap_for_big_tensors(True)
    try:
        yield
    finally:
        if heap:
            _glibc_heap_for_big_tensors(False)
        if flushing:
            torch.set_flush_denormal(False)
        if threads:
            torch.set_num_threads(previous_threads)


_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # mallopt parameters (glibc's malloc.h)
_GLIBC_DEFAULTS = {_M_TRIM_THRESHOLD: 128 * 1024, _M_MMAP_MAX: 65536}


def _glibc_heap_for_big_tensors(on: bool) -> bool:
    """Serve big allocations from the heap and keep freed memory (glibc), or put back the defaults.

    glibc maps every allocation over its mmap threshold (at most 32 MB) with its own mmap and
    unmaps it when freed, so each step's large activations (the encoder's are (256 x 512, 256)
    floats, 134 MB) come back as fresh pages the kernel must fault in and zero: that made the
    encoder's forward+backward 1.5x slower on this 2-core VM (docs/training.md). True when set.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    values = {_M_TRIM_THRESHOLD: 1 << 30, _M_MMAP_MAX: 0} if on else _GLIBC_DEFAULTS
    return all(mallopt(param, value) == 1 for param, value in values.items())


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
        max_train_episodes=config.max_train_episodes,
        num_points=fields.get("num_points"),  # fewer than stored: farthest point subsampling
        use_rgb=bool(fields.get("use_rgb", False)),
    )
    if len(train_set) == 0:
        raise FastDPError(f"{path} has no training samples")
    val_set = train_set.get_validation_dataset() if config.val_ratio > 0 else None
    policy_config = policy_config_for_dataset(fields, train_set.shapes)
    validate_config(policy_config)  # before anything is written
    return train_set, val_set, policy_config


def check_run_dir(
    run: RunDir, resume: bool, overwrite: bool, policy_config: PolicyConfig, config: TrainConfig
) -> None:
    """FastDPError unless `run` can be resumed with these configs (`resume`), or started."""
    if resume:
        if not run.can_resume():
            raise FastDPError(f"nothing to resume: {run.path} has no checkpoints/latest")
        saved = run.read_config()
        given = {"policy": policy_config.to_dict(), "train": config.to_dict()}
        for section in ("policy", "train"):
            for name, old in saved.get(section, {}).items():
                if section == "train" and name not in RESUME_LOCKED:
                    continue
                new = given[section].get(name)
                if (list(new) if isinstance(new, tuple) else new) != old:
                    raise FastDPError(
                        f"--resume: {name} is {new!r} here but {old!r} in {run.config_path};"
                        " a resumed run keeps its model and optimisation settings"
                    )
    elif not run.is_empty():
        if not overwrite:
            raise FastDPError(f"{run.path} exists; pass --resume to continue it or --overwrite")
        if not run.looks_like_a_run():
            raise FastDPError(f"{run.path} is not a fastdp run directory; refusing to overwrite it")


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

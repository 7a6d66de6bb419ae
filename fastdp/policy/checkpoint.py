"""Checkpoints: config.json + model.safetensors (+ ema.safetensors) + normalizer.safetensors.

Nothing here unpickles: weights are safetensors, configuration is JSON. This module reads and
writes the files; `FastDPPolicy.from_pretrained` builds the policy from what it reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch

from fastdp import __version__
from fastdp.data.normalizer import LimitsNormalizer
from fastdp.errors import FastDPError
from fastdp.policy.config import PolicyConfig, saved_policy_fields

CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
NORMALIZER_FILE = "normalizer.safetensors"
RUN_CHECKPOINTS = ("final", "latest")  # a run dir resolves to the first of these that exists


def _cpu_tensors(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: t.detach().to("cpu").contiguous() for name, t in state_dict.items()}


def save_policy(policy, directory, ema_state_dict=None, extra_config: dict | None = None) -> Path:
    """Write a checkpoint folder (created if needed); returns its path.

    The trainer makes this atomic by writing into a temporary folder and renaming it.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = {
        "policy": policy.config.to_dict(),
        **(extra_config or {}),
        "fastdp_version": __version__,
    }
    (directory / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    safetensors.torch.save_file(_cpu_tensors(policy.state_dict()), str(directory / MODEL_FILE))
    if ema_state_dict is not None:
        safetensors.torch.save_file(_cpu_tensors(ema_state_dict), str(directory / EMA_FILE))
    policy.normalizer.save(directory / NORMALIZER_FILE)
    return directory


def resolve_checkpoint(path) -> Path:
    """A checkpoint dir as it is; a run dir -> RUN/checkpoints/final, else .../latest."""
    path = Path(path)
    if not path.exists():
        raise FastDPError(f"no such run or checkpoint: {path}")
    if (path / MODEL_FILE).is_file():
        return path
    for name in RUN_CHECKPOINTS:
        candidate = path / "checkpoints" / name
        if (candidate / MODEL_FILE).is_file():
            return candidate
    raise FastDPError(
        f"{path} is neither a checkpoint (no {MODEL_FILE}) nor a run with "
        f"checkpoints/final or checkpoints/latest"
    )


def read_run_config(path) -> dict:
    """The config.json of the checkpoint that `path` resolves to."""
    config_path = resolve_checkpoint(path) / CONFIG_FILE
    if not config_path.is_file():
        raise FastDPError(f"checkpoint {config_path.parent} has no {CONFIG_FILE}")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise FastDPError(
            f"{config_path} is not valid JSON ({exc.msg}, line {exc.lineno})"
        ) from exc
    if not isinstance(config, dict) or not isinstance(config.get("policy"), dict):
        raise FastDPError(f"{config_path} has no 'policy' section")
    return config


def weights_mismatch(expected: dict, loaded: dict, config: PolicyConfig) -> str | None:
    """One line saying how the loaded weights disagree with the config, or None."""
    missing = sorted(set(expected) - set(loaded))
    unexpected = sorted(set(loaded) - set(expected))
    shapes = [
        f"{name} {tuple(loaded[name].shape)} vs {tuple(expected[name].shape)}"
        for name in sorted(set(expected) & set(loaded))
        if loaded[name].shape != expected[name].shape
    ]
    if not (missing or unexpected or shapes):
        return None
    other = {"mamba": "unet", "unet": "mamba"}.get(config.backbone)
    hint = ""
    if any(n.startswith("model.layers.") for n in unexpected) and other == "mamba":
        hint = " (they look like a mamba backbone)"
    if any(n.startswith("model.down_modules.") for n in unexpected) and other == "unet":
        hint = " (they look like a unet backbone)"
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    if shapes:
        parts.append(f"{len(shapes)} with other shapes (e.g. {shapes[0]})")
    return f"weights do not match the config (backbone {config.backbone}){hint}: " + ", ".join(
        parts
    )


@dataclass
class Checkpoint:
    """What a checkpoint folder holds: the policy config, normalizer and one set of weights."""

    directory: Path
    config: PolicyConfig
    normalizer: LimitsNormalizer
    weights: Path  # the safetensors file `state` was read from
    state: dict[str, torch.Tensor]


def read_checkpoint(path, use_ema: bool = True, backbone: str | None = None) -> Checkpoint:
    """Read a checkpoint or run dir; EMA weights when present and use_ema.

    backbone: when given, FastDPError unless the checkpoint's backbone is this one.
    """
    directory = resolve_checkpoint(path)
    config = PolicyConfig.from_dict(saved_policy_fields(read_run_config(directory)["policy"]))
    if backbone is not None and config.backbone != backbone:
        raise FastDPError(
            f"checkpoint {directory} has a {config.backbone} backbone, not the requested {backbone}"
        )
    if not (directory / NORMALIZER_FILE).is_file():
        raise FastDPError(f"checkpoint {directory} has no {NORMALIZER_FILE}")
    normalizer = LimitsNormalizer.load(directory / NORMALIZER_FILE)
    weights = directory / (EMA_FILE if use_ema and (directory / EMA_FILE).is_file() else MODEL_FILE)
    try:
        state = safetensors.torch.load_file(str(weights), device="cpu")
    except Exception as exc:  # safetensors raises its own error types for bad headers
        raise FastDPError(f"{weights} is not a readable safetensors file ({exc})") from exc
    return Checkpoint(directory, config, normalizer, weights, state)

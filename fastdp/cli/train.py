"""`fastdp train DATASET --out RUN`: train a FastDP (or UNet) policy; see docs/training.md."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fastdp.errors import FastDPError

UNET_PRESETS = ("full", "small")
DEVICES = ("auto", "cpu", "cuda")


def _read_config_file(path: Path) -> dict:
    """The policy/train sections of a saved config.json (a file, run dir or checkpoint dir)."""
    if path.is_dir():
        path = path / "config.json"
    if not path.is_file():
        raise FastDPError(f"no config file at {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FastDPError(f"{path} is not valid JSON ({exc.msg}, line {exc.lineno})") from exc
    if not isinstance(data, dict) or not ({"policy", "train"} & set(data)):
        raise FastDPError(f"{path} has neither a 'policy' nor a 'train' section")
    return data


def _configs(base: dict, policy_flags: dict, train_flags: dict):
    """(policy fields, TrainConfig): `base` sections with the flags given explicitly on top."""
    from fastdp.policy.config import UNET_SMALL_DOWN_DIMS, PolicyConfig
    from fastdp.training import TrainConfig

    policy = dict(base.get("policy", {}))
    preset = policy_flags.pop("unet_preset")
    if preset is not None:
        full = PolicyConfig().unet_down_dims
        policy["unet_down_dims"] = list(UNET_SMALL_DOWN_DIMS if preset == "small" else full)
    policy.update({k: v for k, v in policy_flags.items() if v is not None})
    train = dict(base.get("train", {}))
    train.update({k: v for k, v in train_flags.items() if v is not None})
    return policy, TrainConfig.from_dict(train)


def _choice(value: str | None, allowed: tuple[str, ...], flag: str) -> None:
    if value is not None and value not in allowed and not value.startswith("cuda:"):
        raise FastDPError(f"{flag} must be one of {', '.join(allowed)}, not {value!r}")


def _print_summary(console: Console, summary: dict) -> None:
    table = Table(title="fastdp train", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    table.add_row("run", summary["run"])
    table.add_row("epochs / steps", f"{summary['epochs']} / {summary['steps']}")
    table.add_row("final loss", f"{summary['final_loss']:.4f}")
    minutes = summary["time_s"] / 60
    rate = summary["samples_per_s"]
    table.add_row("time", f"{minutes:.1f} min" + (f", {rate:.0f} samples/s" if rate else ""))
    if summary["stopped"]:
        table.add_row("stopped", summary["stopped"])
    if summary["evaluations"]:
        best = summary["protocol_score"]
        n = min(5, len(summary["evaluations"]))
        table.add_row("success (DP3 protocol)", f"{best:.0%}  (mean of the {n} best evaluations)")
        last = summary["evaluations"][-1]
        table.add_row("success (last eval)", f"{last['success_rate']:.0%} at epoch {last['epoch']}")
    table.add_row("checkpoint", str(Path(summary["run"]) / "checkpoints" / "final"))
    console.print(table)


def train_command(
    dataset: Path = typer.Argument(..., help="Replay buffer (zarr, DP3 layout) to train on."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory to write."),
    backbone: str = typer.Option(None, help="Denoiser: mamba (FastDP) or unet. (default: mamba)"),
    unet_preset: str = typer.Option(
        None,
        help="UNet down dims: full 512-1024-2048 (255M) or small 184-368-736 (35.7M, near "
        "the paper's 35.5M). (default: full)",
    ),
    epochs: int = typer.Option(
        None, help="Epochs to plan the run over; with --budget-minutes, the most. (default: 3000)"
    ),
    batch_size: int = typer.Option(
        None, help="Batch size, per process under torchrun. (default: 128)"
    ),
    lr: float = typer.Option(None, help="AdamW learning rate. (default: 1e-4)"),
    consecutive_windows: int = typer.Option(
        None,
        help="Draw batches as runs of this many neighbouring windows: they share observation "
        "frames, which the encoder then runs once (faster steps). 1: independent windows, as "
        "DP3. (default: 1)",
    ),
    num_points: int = typer.Option(
        None,
        help="Points per cloud; fewer than stored: FPS. (default: all stored)",
    ),
    seed: int = typer.Option(None, help="Seed of model init, batches and noise. (default: 0)"),
    device: str = typer.Option(None, help="auto, cpu or cuda. (default: auto)"),
    resume: bool = typer.Option(False, "--resume", help="Continue RUN from its latest."),
    config: Path = typer.Option(
        None, help="A saved config.json (or run dir) to start from; flags given override it."
    ),
    checkpoint_every: int = typer.Option(None, help="Epochs between checkpoints. (default: 50)"),
    eval_every: int = typer.Option(
        None, help="Epochs between rollouts of the EMA policy; 0 turns them off. (default: 0)"
    ),
    eval_episodes: int = typer.Option(None, help="Episodes per evaluation. (default: 20)"),
    eval_workers: int = typer.Option(None, help="Env processes per evaluation. (default: 1)"),
    env: str = typer.Option(None, help="Task to evaluate on. (default: the dataset's task)"),
    max_minutes: float = typer.Option(
        None, help="Time budget: stop after the epoch in which it runs out, writing final."
    ),
    budget_minutes: float = typer.Option(
        None,
        help="Plan the run to this many minutes: the epochs that fit (at most --epochs) and the "
        "LR schedule over them, measured from the first epochs. The CPU user's one flag.",
    ),
    threads: int = typer.Option(None, help="torch.set_num_threads. (default: torch's default)"),
    val_ratio: float = typer.Option(
        None, help="Share of episodes held out for a validation loss. (default: 0)"
    ),
    max_train_episodes: int = typer.Option(
        None,
        help="Train on this many of the dataset's episodes, a seeded choice (DP3's "
        "max_train_episodes). (default: all)",
    ),
    warmup: bool = typer.Option(
        None,
        "--warmup/--no-warmup",
        help="Historical-action warm-up. (default: on)",
    ),
    condition_on_prior: bool = typer.Option(
        None,
        "--condition-on-prior/--no-condition-on-prior",
        help="FiLM also sees an embedding of the prior chunk. (default: off)",
    ),
    logger: str = typer.Option(
        None, help="Also log to tensorboard (RUN/tensorboard) or wandb (offline). (default: none)"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing RUN."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a live bar."),
) -> None:
    """Train a policy on DATASET into RUN (checkpoints, metrics.jsonl, loss/success plots)."""
    from fastdp.policy.config import BACKBONES
    from fastdp.training import train
    from fastdp.training.loggers import LOGGERS

    _choice(backbone, BACKBONES, "--backbone")
    _choice(unet_preset, UNET_PRESETS, "--unet-preset")
    _choice(device, DEVICES, "--device")
    _choice(logger, LOGGERS, "--logger")
    if resume and overwrite:
        raise FastDPError("--resume and --overwrite contradict each other; pick one")
    if resume and config is not None:
        raise FastDPError("--resume takes its config from RUN/config.json; drop --config")
    base = {}
    if resume:
        if not (out / "config.json").is_file():
            raise FastDPError(f"nothing to resume: {out} has no config.json")
        base = _read_config_file(out)
    elif config is not None:
        base = _read_config_file(config)
    policy_fields, train_config = _configs(
        base,
        {
            "backbone": backbone,
            "unet_preset": unet_preset,
            "num_points": num_points,
            "warmup": warmup,
            "condition_on_prior": condition_on_prior,
        },
        {
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "consecutive_windows": consecutive_windows,
            "seed": seed,
            "device": device,
            "checkpoint_every": checkpoint_every,
            "eval_every": eval_every,
            "eval_episodes": eval_episodes,
            "eval_workers": eval_workers,
            "env": env,
            "max_minutes": max_minutes,
            "budget_minutes": budget_minutes,
            "threads": threads,
            "val_ratio": val_ratio,
            "max_train_episodes": max_train_episodes,
            "logger": logger,
        },
    )
    console = Console()
    result = train(
        dataset,
        out,
        policy_fields,
        train_config,
        resume=resume,
        overwrite=overwrite,
        progress=progress,
        console=console,
    )
    if int(os.environ.get("RANK", "0")) == 0:
        _print_summary(console, result.summary)


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)

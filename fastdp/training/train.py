"""`TrainConfig` and `train()`: the whole training loop, top to bottom (single process or DDP).

Under `torchrun` (WORLD_SIZE > 1) every rank trains its own shard of the seeded per-epoch
permutation with DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 alone logs,
evaluates and writes files. See docs/training.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console

import fastdp
from fastdp.errors import FastDPError
from fastdp.policy.config import PolicyConfig, config_from_dict
from fastdp.training import run_io, setup
from fastdp.training.ema import EMA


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
    val_ratio: float = 0.0  # share of episodes held out for the validation loss
    checkpoint_every: int = 50  # epochs; `latest` follows, `final` is written at the end
    eval_every: int = 0  # epochs between rollouts of the EMA policy (0: no evaluation)
    eval_episodes: int = 20
    eval_seed: int = 100_000  # env seeds eval_seed + j: away from the seeds demos are collected on
    eval_workers: int = 1
    env: str | None = None  # task to evaluate on; None: the dataset's `task` attribute
    max_minutes: float | None = None  # stop after the epoch in which this budget runs out
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int | None = None  # torch.set_num_threads; None leaves torch's default

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "checkpoint_every", "eval_episodes", "eval_workers"):
            if int(getattr(self, name)) < 1:
                raise FastDPError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.eval_every < 0 or self.lr_warmup_steps < 0 or self.lr <= 0:
            raise FastDPError("eval_every and lr_warmup_steps must be >= 0 and lr > 0")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise FastDPError(f"max_minutes must be positive, got {self.max_minutes}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        return config_from_dict(cls, data, "train")


@dataclass
class TrainResult:
    policy: torch.nn.Module  # the trained policy (this rank's copy)
    ema_policy: torch.nn.Module  # its EMA: the one evaluated and saved as ema.safetensors
    summary: dict


def lr_lambda(total_steps: int, warmup_steps: int):
    """Linear warm-up to 1, then a half cosine down to 0 at `total_steps` (diffusers' shape)."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return step / max(1, warmup_steps)
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))

    return factor


def epoch_shard(
    n_samples: int, seed: int, epoch: int, rank: int, world: int, batch_size: int = 1
) -> np.ndarray:
    """This rank's sample order in `epoch`: a permutation seeded by (seed, epoch), padded by
    repeating its start to whole batches on every rank, then every world-th entry from rank.

    Every batch is full (one shape for torch.compile) and each epoch visits every sample.
    """
    order = np.random.default_rng([seed, epoch]).permutation(n_samples)
    per_rank = math.ceil(n_samples / (world * batch_size)) * batch_size
    return np.resize(order, per_rank * world)[rank::world]


def protocol_score(success_rates: list[float]) -> float | None:
    """DP3's score: the mean of the 5 best evaluations (of all of them when fewer)."""
    if not success_rates:
        return None
    return float(np.mean(sorted(success_rates, reverse=True)[:5]))


def train_step(model, policy, batch: dict, optimizer, scheduler, ema: EMA, world: int) -> float:
    """One optimisation step; returns the loss (mean over ranks).

    A non-finite loss is returned before anything is updated, so the weights stay as they were.
    `model` is the loss module (DDP-wrapped under torchrun), `policy` the bare policy inside it.
    """
    loss = model(batch)
    loss_value = setup.mean_over_ranks(loss.detach(), world)
    if not math.isfinite(loss_value):
        return loss_value
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    scheduler.step()
    ema.step(policy)
    return loss_value


# --------------------------------------------------------------------------- the loop


def train(
    dataset: str | Path,
    out: str | Path,
    policy_config: PolicyConfig | dict | None = None,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    console: Console | None = None,
    stop_after_epoch: int | None = None,
) -> TrainResult:
    """Train a policy on the replay buffer `dataset` into the run directory `out`.

    policy_config: a PolicyConfig (its shapes must fit the dataset) or a dict of its fields (the
    shapes not given come from the dataset); None: the defaults with the dataset's shapes, or
    when resuming the run's own (likewise `config`).
    stop_after_epoch: stop after that epoch as a spent time budget does (staged runs, tests);
    the learning-rate schedule stays planned over `config.epochs`.
    """
    saved = Path(out) / "config.json"
    if resume and saved.is_file():  # resuming: what is not given is what the run was trained with
        saved_config = json.loads(saved.read_text())
        policy_config = saved_config["policy"] if policy_config is None else policy_config
        config = TrainConfig.from_dict(saved_config["train"]) if config is None else config
    config = config or TrainConfig()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    device = setup.resolve_device(config.device, local_rank)
    init_here = world > 1 and not dist.is_initialized()
    if init_here:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        backend = "nccl" if device.type == "cuda" else "gloo"
        # rank 0 alone evaluates; the others wait at the next collective for as long as that takes
        dist.init_process_group(backend, timeout=datetime.timedelta(hours=2))
    # Adam's second moments of weights with tiny gradients underflow into denormal floats, and
    # CPU arithmetic on those is slow (sqrt of 1M denormals: 8.7 ms vs 0.5 ms on this 2-core VM,
    # and whole AdamW steps were seen 10x slower); flush them to zero.
    flushing = device.type == "cpu" and torch.set_flush_denormal(True)
    try:
        return _train(
            Path(dataset), Path(out), policy_config, config, resume, overwrite, progress,
            console or Console(), stop_after_epoch, device, rank, world,
        )  # fmt: skip
    finally:
        if flushing:
            torch.set_flush_denormal(False)
        if init_here:
            dist.destroy_process_group()


def _train(
    dataset: Path,
    run_dir: Path,
    policy_spec: PolicyConfig | dict | None,
    config: TrainConfig,
    resume: bool,
    overwrite: bool,
    progress: bool,
    console: Console,
    stop_after_epoch: int | None,
    device: torch.device,
    rank: int,
    world: int,
) -> TrainResult:
    from fastdp.policy import FastDPPolicy

    is_main = rank == 0
    if config.threads:
        torch.set_num_threads(config.threads)
    checkpoints, latest = run_dir / "checkpoints", run_dir / "checkpoints" / "latest"
    metrics_path = run_dir / "metrics.jsonl"

    # ---- check everything before touching the run directory
    if isinstance(policy_spec, PolicyConfig):
        fields = policy_spec.to_dict()
    else:
        fields = dict(policy_spec or {})
    train_set, val_set, policy_config = setup.open_dataset(dataset, fields, config)
    setup.check_run_dir(run_dir, resume, overwrite, policy_config, config)
    task, env_kwargs = setup.eval_setup(config, train_set, policy_config)
    setup.barrier(world)  # every rank has checked before rank 0 changes anything
    if is_main:
        if not resume and run_dir.exists() and overwrite:
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        run_io.clean_stale(checkpoints)
        run_config = {"policy": policy_config.to_dict(), "train": config.to_dict(), "task": task}
        run_config.update(dataset=str(dataset.resolve()), fastdp_version=fastdp.__version__)
        run_config["camera"] = train_set.attrs.get("camera")  # eval renders as the data was
        run_io.atomic_write_text(run_dir / "config.json", json.dumps(run_config, indent=2) + "\n")
    setup.barrier(world)

    # ---- model, EMA, optimizer, schedule (restored from `latest` when resuming)
    setup.seed_everything(config.seed)
    if resume:
        policy = FastDPPolicy.from_pretrained(latest, use_ema=False, device=str(device))
        ema = EMA(policy, power=config.ema_power, max_decay=config.ema_max_decay)
        ema_source = FastDPPolicy.from_pretrained(latest, use_ema=True, device=str(device))
        ema.model.load_state_dict(ema_source.state_dict())
        del ema_source
    else:
        policy = FastDPPolicy(policy_config, train_set.get_normalizer()).to(device)
        ema = EMA(policy, power=config.ema_power, max_decay=config.ema_max_decay)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        trainable, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    shard_len = len(epoch_shard(len(train_set), config.seed, 0, rank, world, config.batch_size))
    steps_per_epoch = shard_len // config.batch_size
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda(config.epochs * steps_per_epoch, config.lr_warmup_steps)
    )
    start_epoch, step, time_before, evals = 0, 0, 0.0, []
    if resume:
        state = run_io.load_trainer_state(latest)
        if state["steps_per_epoch"] != steps_per_epoch:
            raise FastDPError(
                f"--resume: the dataset now gives {steps_per_epoch} batches per epoch, the run "
                f"had {state['steps_per_epoch']}; resume on the dataset it was trained on"
            )
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["lr_scheduler"])
        ema.load_state_dict(state["ema"])
        run_io.restore_rng_state(state["rng"][min(rank, len(state["rng"]) - 1)])
        start_epoch, step = int(state["epoch"]), int(state["step"])
        time_before, evals = float(state["time_s"]), list(state["evals"])
        if is_main:
            run_io.truncate_metrics(metrics_path, start_epoch)
            console.print(f"resuming {run_dir} after epoch {start_epoch} (step {step})")
    else:
        torch.manual_seed(config.seed + rank)  # each rank draws its own diffusion noise
    model = setup.LossModule(policy)
    if world > 1:
        device_ids = [device.index] if device.type == "cuda" else None
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=device_ids)

    def save_checkpoint(epoch: int, link_final: bool) -> None:
        """Rank 0 writes epoch_XXXX atomically, then points `latest` (and `final`) at it."""
        if not all(bool(torch.isfinite(p).all()) for p in trainable):
            raise FastDPError(f"non-finite weights after epoch {epoch}; no checkpoint written")
        rng_states = setup.gather_rng(world, rank)
        if is_main:
            name = run_io.checkpoint_name(epoch)
            meta = {"train": config.to_dict(), "task": task, "dataset": str(dataset.resolve())}
            meta["camera"] = train_set.attrs.get("camera")
            meta.update(epoch=epoch, step=step)
            trainer_state = {
                "epoch": epoch,
                "step": step,
                "steps_per_epoch": steps_per_epoch,
                "optimizer": optimizer.state_dict(),
                "lr_scheduler": scheduler.state_dict(),
                "ema": ema.state_dict(),
                "rng": rng_states,
                "time_s": time_before + (time.perf_counter() - loop_start),
                "evals": evals,
            }
            if run_io.link_target(checkpoints, "latest") != name:

                def write(tmp: Path) -> None:
                    policy.save_pretrained(
                        tmp, ema_state_dict=ema.model.state_dict(), extra_config=meta
                    )

                run_io.write_checkpoint_dir(checkpoints, name, write, trainer_state)
                run_io.point_link(checkpoints, "latest", name)
            if link_final:
                run_io.point_link(checkpoints, "final", name)
            run_io.prune_trainer_states(checkpoints, keep=[name])
        setup.barrier(world)

    # ---- the loop: one seeded permutation per epoch, this rank's shard of it in batches
    loop_start = time.perf_counter()
    budget_s = config.max_minutes * 60 if config.max_minutes else None
    last_loss, stop_reason, record = float("nan"), None, {}
    bar = run_io.TrainProgress(
        progress and is_main, console if is_main else None, start_epoch, config.epochs,
        steps_per_epoch,
    )  # fmt: skip
    if start_epoch >= config.epochs and is_main:
        console.print(f"{run_dir} has trained all {config.epochs} epochs; raise --epochs to go on")
    with bar:
        for epoch in range(start_epoch, config.epochs):
            model.train()
            epoch_start = time.perf_counter()
            order = epoch_shard(len(train_set), config.seed, epoch, rank, world, config.batch_size)
            loss_sum = 0.0
            for first in range(0, len(order), config.batch_size):
                indices = order[first : first + config.batch_size]
                batch = setup.to_device(train_set.get_batch(indices), device)
                loss_value = train_step(model, policy, batch, optimizer, scheduler, ema, world)
                if not math.isfinite(loss_value):
                    good = run_io.link_target(checkpoints, "latest")
                    raise FastDPError(
                        f"non-finite loss ({loss_value}) at epoch {epoch + 1}, step {step + 1}; "
                        "training stopped (check the dataset for NaN/inf, or lower --lr); last "
                        f"good checkpoint: {checkpoints / good if good else 'none written yet'}"
                    )
                step += 1
                loss_sum += loss_value
                last_loss = loss_value
                rate = (first + len(indices)) * world / (time.perf_counter() - epoch_start)
                bar.advance(epoch + 1, loss_value, scheduler.get_last_lr()[0], rate)
            done = epoch + 1
            epoch_s = time.perf_counter() - epoch_start
            elapsed = time.perf_counter() - loop_start
            if done < config.epochs and stop_after_epoch is not None and done >= stop_after_epoch:
                stop_reason = f"stopped after epoch {done} as asked"
            if done < config.epochs and budget_s is not None:
                if setup.rank0_decides(elapsed >= budget_s, world):
                    stop_reason = f"time budget of {config.max_minutes:g} min spent"
            last = done == config.epochs or stop_reason is not None
            checkpoint_due = last or done % config.checkpoint_every == 0
            record = {
                "epoch": done,
                "step": step,
                "loss": loss_sum / steps_per_epoch,
                "lr": scheduler.get_last_lr()[0],
                "samples_per_s": len(order) * world / epoch_s,
                "time_s": time_before + elapsed,
            }
            if is_main and val_set is not None and len(val_set) and checkpoint_due:
                record["val_loss"] = setup.validation_loss(
                    ema.model, val_set, config.batch_size, device
                )
            if is_main and config.eval_every > 0 and (last or done % config.eval_every == 0):
                result = setup.evaluate(ema.model, task, config, env_kwargs, device)
                record.update(success_rate=result["success_rate"], success_ci95=result["ci95"])
                evals.append({"epoch": done, "success_rate": result["success_rate"]})
                lo, hi = result["ci95"]
                bar.print(
                    f"epoch {done}: success {result['n_success']}/{result['episodes']} = "
                    f"{result['success_rate']:.0%} (95% CI {lo:.0%}-{hi:.0%}) on {task}"
                )
            if is_main:
                run_io.append_metrics(metrics_path, record)
            if checkpoint_due:
                save_checkpoint(done, link_final=last)
                if is_main:
                    run_io.plot_curves(run_io.read_metrics(metrics_path), run_dir)
                    bar.print(run_io.describe_record(record, config.epochs))
            if stop_reason:
                break

    rates = [e["success_rate"] for e in evals]
    summary = {
        "run": str(run_dir),
        "epochs": record.get("epoch", start_epoch),
        "steps": step,
        "final_loss": last_loss,
        "time_s": record.get("time_s", time_before),
        "samples_per_s": record.get("samples_per_s"),
        "stopped": stop_reason,
        "evaluations": evals,
        "protocol_score": protocol_score(rates),
        "last_success_rate": rates[-1] if rates else None,
    }
    if is_main:
        run_io.atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return TrainResult(policy=policy, ema_policy=ema.model, summary=summary)

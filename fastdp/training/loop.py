"""`train()`: the training loop, top to bottom — configs in, checks, model and optimiser, epochs of
batches, evaluation, checkpoints, summary — single process or DDP.

Under `torchrun` (WORLD_SIZE > 1) every rank trains its own shard of the seeded per-epoch
permutation with DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 alone logs,
evaluates and writes files. See docs/training.md.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

import fastdp
from fastdp.errors import FastDPError
from fastdp.policy.config import PolicyConfig
from fastdp.training import budget, ddp, display, evaluation, loggers, plots, rng, setup
from fastdp.training.config import TrainConfig
from fastdp.training.ema import EMA
from fastdp.training.run_io import RunDir
from fastdp.training.step import LossModule, lr_lambda, to_device, train_step


@dataclass
class TrainResult:
    policy: torch.nn.Module  # the trained policy (this rank's copy)
    ema_policy: torch.nn.Module  # its EMA: the one evaluated and saved as ema.safetensors
    summary: dict


def epoch_shard(
    n_samples: int, seed: int, epoch: int, rank: int, world: int, batch_size: int = 1,
    consecutive: int = 1,
) -> np.ndarray:  # fmt: skip
    """This rank's sample order in `epoch`, seeded by (seed, epoch): padded by repeating its start
    to whole batches on every rank, then every world-th batch from rank.

    consecutive = R > 1: the order is a permutation of runs of R neighbouring samples (their
    boundaries shifted by a seeded offset each epoch), so a batch holds windows that overlap and
    share frames (`TrainConfig.consecutive_windows`). R = 1 is a plain permutation. Every batch
    is full (one shape for torch.compile) and each epoch visits every sample.
    """
    rng = np.random.default_rng([seed, epoch])
    offset = int(rng.integers(consecutive)) if consecutive > 1 else 0
    starts = np.arange(-offset, n_samples, consecutive)  # (runs,)
    order = (starts[rng.permutation(len(starts))][:, None] + np.arange(consecutive)).reshape(-1)
    order = order[(order >= 0) & (order < n_samples)]  # the runs cut at either end
    per_rank = math.ceil(n_samples / (world * batch_size)) * batch_size
    batches = np.resize(order, per_rank * world).reshape(-1, batch_size)
    return batches[rank::world].reshape(-1)


def protocol_score(success_rates: list[float]) -> float | None:
    """DP3's score: the mean of the 5 best evaluations (of all of them when fewer)."""
    if not success_rates:
        return None
    return float(np.mean(sorted(success_rates, reverse=True)[:5]))


@dataclass
class Optimisation:
    """What a step changes: the policy, its EMA, AdamW and the LR schedule; `model` is the loss
    module around the policy (in DDP under torchrun)."""

    policy: torch.nn.Module
    ema: EMA
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    steps_per_epoch: int
    model: torch.nn.Module | None = None

    @property
    def lr(self) -> float:
        return self.scheduler.get_last_lr()[0]


@dataclass
class Counters:
    """How far the run has come; saved in (and restored from) the trainer state."""

    epoch: int = 0  # completed epochs
    step: int = 0
    time_before: float = 0.0  # seconds of training loop in earlier sessions of this run
    evals: list[dict] = field(default_factory=list)
    last_loss: float = float("nan")
    planned_epochs: int | None = None  # with a time budget: the epochs planned to fit it
    lr_anchor: tuple[int, float] | None = None  # where the last re-plan left the LR cosine
    # with a time budget: (epoch, time_s) at each epoch's end, the pace the re-plans read
    epoch_times: list[tuple[int, float]] = field(default_factory=list)
    session_start: float = field(default_factory=time.perf_counter)

    def time_s(self) -> float:
        return self.time_before + (time.perf_counter() - self.session_start)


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

    policy_config: a PolicyConfig (its shapes must fit the dataset) or a dict of its fields (shapes
    not given come from the dataset); None: the defaults, or resuming, the run's own (so `config`).
    stop_after_epoch: stop after it as a spent time budget does (staged runs, tests); the LR
    schedule stays planned over `config.epochs`.
    """
    dataset, run, console = Path(dataset), RunDir(out), console or Console()
    fields, config = setup.configs_for_run(run, resume, policy_config, config)
    ranks = ddp.Ranks.from_env()
    device = setup.resolve_device(config.device, ranks.local_rank)
    with ddp.process_group(device, ranks.world), setup.torch_settings(device, config.threads):
        # ---- check everything before touching the run directory
        train_set, val_set, policy_config = setup.open_dataset(dataset, fields, config)
        setup.check_run_dir(run, resume, overwrite, policy_config, config)
        task, env_kwargs = setup.eval_setup(config, train_set, policy_config)
        origin = {"task": task, "dataset": str(dataset.resolve())}
        origin["camera"] = train_set.attrs.get("camera")  # eval renders as the data was
        origin["train_episodes"] = [int(i) for i in train_set.train_episodes]
        logger = loggers.make_logger(config.logger if ranks.is_main else "none", run.path)
        ddp.barrier(ranks.world)  # every rank has checked before rank 0 changes anything
        if ranks.is_main:
            run.start(_run_config(policy_config, config, origin), overwrite and not resume)
        ddp.barrier(ranks.world)

        # ---- model, EMA, optimizer, schedule (restored from `latest` when resuming)
        rng.seed_everything(config.seed)
        latest = run.latest if resume else None
        opt = _optimisation(policy_config, train_set, config, device, ranks, latest)
        counters = _counters(opt, run, resume, config, ranks, console)
        opt.model = ddp.wrap(LossModule(opt.policy), device, ranks.world)

        # ---- the loop: one seeded permutation per epoch, this rank's shard of it in batches
        meta = {"train": config.to_dict(), **origin}  # what each checkpoint's config.json adds
        counters.session_start, stop_reason, record = time.perf_counter(), None, {}
        if counters.epoch >= config.epochs and ranks.is_main:
            console.print(f"{run.path} has trained all {config.epochs} epochs; "
                          "raise --epochs to go on")  # fmt: skip
        bar = display.TrainProgress(progress and ranks.is_main, console if ranks.is_main else None,
                                    counters.epoch, config.epochs, opt.steps_per_epoch)  # fmt: skip
        with bar, contextlib.closing(logger):
            for epoch in range(counters.epoch, config.epochs):
                order = epoch_shard(len(train_set), config.seed, epoch, ranks.rank, ranks.world,
                                    config.batch_size, config.consecutive_windows)  # fmt: skip
                record = _train_epoch(opt, train_set, order, counters, bar, run, device, ranks)
                done = counters.epoch = epoch + 1
                if config.budget_minutes:  # the epoch before evaluated: its time is in the pace
                    evaluated = (
                        config.eval_every > 0 and done > 1 and (done - 1) % config.eval_every == 0
                    )
                    _follow_budget(opt, config, counters, ranks, bar, evaluated)
                stop_reason = _stop_reason(done, config, stop_after_epoch, counters, ranks.world)
                last = done == config.epochs or stop_reason is not None
                checkpoint_due = last or done % config.checkpoint_every == 0
                if ranks.is_main and val_set is not None and len(val_set) and checkpoint_due:
                    record["val_loss"] = evaluation.validation_loss(
                        opt.ema.model, val_set, config.batch_size, device)  # fmt: skip
                evaluate_now = config.eval_every > 0 and (last or done % config.eval_every == 0)
                result = None
                if ranks.is_main and evaluate_now:
                    result = _evaluate(opt, task, config, env_kwargs, device, record, counters, bar)
                if ranks.is_main:
                    run.append_metrics(record)
                    logger.log_epoch(record, result)
                if checkpoint_due:
                    _save_checkpoint(run, opt, counters, meta, ranks, final=last)
                    if ranks.is_main:
                        plots.plot_curves(run.read_metrics(), run.path)
                        planned = counters.planned_epochs or config.epochs
                        bar.print(display.describe_record(record, planned))
                if stop_reason:
                    break

    summary = _summary(run, counters, record, stop_reason)
    if ranks.is_main:
        run.write_summary(summary)
    return TrainResult(policy=opt.policy, ema_policy=opt.ema.model, summary=summary)


# --------------------------------------------------------------------------- its parts


def _run_config(policy_config: PolicyConfig, config: TrainConfig, origin: dict) -> dict:
    """What `config.json` holds: enough to rebuild the model, the training and the env."""
    return {
        "policy": policy_config.to_dict(),
        "train": config.to_dict(),
        "task": origin["task"],
        "dataset": origin["dataset"],
        "fastdp_version": fastdp.__version__,
        "camera": origin["camera"],
        "train_episodes": origin["train_episodes"],  # dataset episode indices trained on
    }


def _optimisation(
    policy_config: PolicyConfig, train_set, config: TrainConfig, device, ranks, latest
) -> Optimisation:
    """A new policy (or, given `latest`, the one saved there), its EMA, AdamW and the schedule."""
    from fastdp.policy import FastDPPolicy

    if latest:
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
    shard = epoch_shard(len(train_set), config.seed, 0, ranks.rank, ranks.world, config.batch_size)
    steps_per_epoch = len(shard) // config.batch_size
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda(config.epochs * steps_per_epoch, config.lr_warmup_steps)
    )
    return Optimisation(policy, ema, optimizer, scheduler, steps_per_epoch)


def _counters(opt: Optimisation, run: RunDir, resume: bool, config, ranks, console) -> Counters:
    """A new run's counters (and its rank's noise seed), or a resumed run's, restored."""
    if not resume:
        torch.manual_seed(config.seed + ranks.rank)  # each rank draws its own diffusion noise
        return Counters()
    counters = _restore(opt, run.load_trainer_state(), ranks.rank, config)
    if ranks.is_main:
        run.truncate_metrics(counters.epoch)
        console.print(f"resuming {run.path} after epoch {counters.epoch} (step {counters.step})")
    return counters


def _evaluate(opt: Optimisation, task, config, env_kwargs, device, record, counters, bar) -> dict:
    """Rollouts of the EMA policy after the epoch just done; booked in `record` and `counters`."""
    result = evaluation.rollouts(opt.ema.model, task, config, env_kwargs, device)
    record.update(success_rate=result["success_rate"], success_ci95=result["ci95"])
    counters.evals.append({"epoch": counters.epoch, "success_rate": result["success_rate"]})
    bar.print(display.describe_evaluation(counters.epoch, result, task))
    return result


def _follow_budget(opt: Optimisation, config, counters: Counters, ranks, bar, evaluated: bool):
    """With --budget-minutes: (re-)plan the epochs that fit and the LR schedule over them."""
    done, planned = counters.epoch, counters.planned_epochs
    counters.epoch_times.append((done, counters.time_s()))
    if not budget.should_replan(done, planned, evaluated, config.eval_every):
        return
    pace = None  # the mean pace, until the first tenth of the plan is done
    if planned is not None and done > max(5, budget.REPLAN_SHARE * planned):
        pace = budget.recent_pace(
            counters.epoch_times, budget.replan_window(planned, config.eval_every)
        )
    new = budget.epochs_that_fit(
        done, counters.time_s(), config.budget_minutes * 60, config.epochs, pace
    )
    counters.planned_epochs = new = int(ddp.from_rank0(new, ranks.world))  # rank 0's
    if new != planned:
        counters.lr_anchor = budget.replan_schedule(
            opt.scheduler, new, opt.steps_per_epoch, config.lr_warmup_steps, planned is None
        )
        bar.plan(new)


def _restore(opt: Optimisation, state: dict, rank: int, config: TrainConfig) -> Counters:
    """Put the trainer state of `latest` into `opt` and this rank's RNGs; how far the run was."""
    if state["steps_per_epoch"] != opt.steps_per_epoch:
        raise FastDPError(
            f"--resume: the dataset now gives {opt.steps_per_epoch} batches per epoch, the run "
            f"had {state['steps_per_epoch']}; resume on the dataset it was trained on"
        )
    opt.optimizer.load_state_dict(state["optimizer"])
    opt.scheduler.load_state_dict(state["lr_scheduler"])
    opt.ema.load_state_dict(state["ema"])
    rng.restore_rng_state(state["rng"][min(rank, len(state["rng"]) - 1)])
    counters = Counters(
        epoch=int(state["epoch"]),
        step=int(state["step"]),
        time_before=float(state["time_s"]),
        evals=list(state["evals"]),
        planned_epochs=state.get("planned_epochs"),
        lr_anchor=tuple(state["lr_anchor"]) if state.get("lr_anchor") else None,
        epoch_times=[tuple(pair) for pair in state.get("epoch_times", [])],
    )
    if counters.planned_epochs is not None:  # the schedule that the budget planned
        budget.plan_schedule(
            opt.scheduler,
            counters.planned_epochs,
            opt.steps_per_epoch,
            config.lr_warmup_steps,
            counters.lr_anchor,
        )
    return counters


def _train_epoch(
    opt: Optimisation, train_set, order: np.ndarray, counters: Counters, bar, run: RunDir,
    device, ranks,
) -> dict:  # fmt: skip
    """Train on `order` (this rank's shard of the epoch) in batches; the epoch's metrics record."""
    opt.model.train()
    batch_size = len(order) // opt.steps_per_epoch  # the shard is whole batches
    epoch_start, loss_sum = time.perf_counter(), 0.0
    for first in range(0, len(order), batch_size):
        indices = order[first : first + batch_size]
        batch = to_device(train_set.get_batch(indices, share_frames=True), device)
        loss = train_step(opt.model, opt.policy, batch, opt.optimizer, opt.scheduler, opt.ema,
                          ranks.world)  # fmt: skip
        if not math.isfinite(loss):
            good = run.latest_name()
            raise FastDPError(
                f"non-finite loss ({loss}) at epoch {counters.epoch + 1}, step {counters.step + 1};"
                " training stopped (check the dataset for NaN/inf, or lower --lr); last good "
                f"checkpoint: {run.checkpoints / good if good else 'none written yet'}"
            )
        counters.step += 1
        loss_sum += loss
        counters.last_loss = loss
        rate = (first + len(indices)) * ranks.world / (time.perf_counter() - epoch_start)
        bar.advance(counters.epoch + 1, loss, opt.lr, rate)
    epoch_s = time.perf_counter() - epoch_start
    return {
        "epoch": counters.epoch + 1,
        "step": counters.step,
        "loss": loss_sum / opt.steps_per_epoch,
        "lr": opt.lr,
        "samples_per_s": len(order) * ranks.world / epoch_s,
        "time_s": counters.time_s(),
    }


def _stop_reason(done: int, config: TrainConfig, stop_after_epoch, counters, world) -> str | None:
    """Why the run stops after epoch `done`, before its planned end (None: it goes on)."""
    if done >= config.epochs:
        return None
    reason = None
    if counters.planned_epochs is not None and done >= counters.planned_epochs:
        reason = f"time budget of {config.budget_minutes:g} min: the {done} epochs planned are done"
    if stop_after_epoch is not None and done >= stop_after_epoch:
        reason = f"stopped after epoch {done} as asked"
    if config.max_minutes is not None:
        elapsed = time.perf_counter() - counters.session_start
        if ddp.rank0_decides(elapsed >= config.max_minutes * 60, world):  # all ranks stop together
            reason = f"time budget of {config.max_minutes:g} min spent"
    return reason


def _save_checkpoint(
    run: RunDir, opt: Optimisation, counters: Counters, meta: dict, ranks, final: bool
) -> None:
    """Every rank checks its weights and hands in its RNG state; rank 0 writes the checkpoint
    (`meta` and the epoch and step go into its config.json)."""
    if not all(bool(torch.isfinite(p).all()) for p in opt.policy.parameters() if p.requires_grad):
        raise FastDPError(f"non-finite weights after epoch {counters.epoch}; no checkpoint written")
    rng_states = ddp.gather_rng(ranks.world, ranks.rank)
    if ranks.is_main:
        trainer_state = {
            "epoch": counters.epoch,
            "step": counters.step,
            "steps_per_epoch": opt.steps_per_epoch,
            "optimizer": opt.optimizer.state_dict(),
            "lr_scheduler": opt.scheduler.state_dict(),
            "ema": opt.ema.state_dict(),
            "rng": rng_states,
            "time_s": counters.time_s(),
            "evals": counters.evals,
            "planned_epochs": counters.planned_epochs,
            "lr_anchor": counters.lr_anchor,
            "epoch_times": counters.epoch_times,
        }

        def write(tmp: Path) -> None:
            extra = {**meta, "epoch": counters.epoch, "step": counters.step}
            opt.policy.save_pretrained(
                tmp, ema_state_dict=opt.ema.model.state_dict(), extra_config=extra
            )

        run.save_checkpoint(counters.epoch, write, trainer_state, final=final)
    ddp.barrier(ranks.world)


def _summary(run: RunDir, counters: Counters, record: dict, stop_reason: str | None) -> dict:
    """What `summary.json` holds and the CLI's final table shows."""
    rates = [e["success_rate"] for e in counters.evals]
    return {
        "run": str(run.path),
        "epochs": record.get("epoch", counters.epoch),
        "steps": counters.step,
        "final_loss": counters.last_loss,
        "time_s": record.get("time_s", counters.time_before),
        "samples_per_s": record.get("samples_per_s"),
        "stopped": stop_reason,
        "planned_epochs": counters.planned_epochs,
        "evaluations": counters.evals,
        "protocol_score": protocol_score(rates),
        "last_success_rate": rates[-1] if rates else None,
    }

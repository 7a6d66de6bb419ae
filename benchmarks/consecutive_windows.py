"""Batches of neighbouring windows (`fastdp train --consecutive-windows R`): loss per step and
step time against independent windows, on a real dataset, same model seed and schedule.

    .venv/bin/python benchmarks/consecutive_windows.py DATA.zarr --steps 500 --runs 1,4 \
        --control-seed 1 --out benchmarks/results/consecutive_windows

Each curve trains FastDP (the dataset's shapes, DP3's optimiser, warm-up 500 steps) for --steps
steps with batches in `fastdp train`'s order (`epoch_shard`, seed 0) and frames shared within the
batch. `--control-seed S` adds R = 1 with batch-order and noise seed S: the spread between two
independent-window curves is the noise that a difference between R = 1 and R > 1 is read against.
Prints, per curve: the median step time, the mean loss over the last 100 steps (and its standard
error), and the largest gap of the 50-step moving average to the R = 1 curve; writes
`curves.json` and `curves.png` to --out.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from fastdp.data.dataset import PointCloudDataset
from fastdp.policy import FastDPPolicy, PolicyConfig
from fastdp.training.ema import EMA
from fastdp.training.loop import epoch_shard
from fastdp.training.setup import _glibc_heap_for_big_tensors
from fastdp.training.step import LossModule, lr_lambda, train_step


def curve(dataset: PointCloudDataset, steps: int, run: int, seed: int, batch_size: int) -> dict:
    """`steps` training steps from model seed 0; batch order and diffusion noise from `seed`."""
    shapes = dataset.shapes
    config = PolicyConfig(
        action_dim=shapes["action"][0], agent_pos_dim=shapes["agent_pos"][0],
        num_points=shapes["point_cloud"][0],
    )  # fmt: skip
    torch.manual_seed(0)
    policy = FastDPPolicy(config, dataset.get_normalizer())
    ema = EMA(policy)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4, betas=(0.95, 0.999),
                                  weight_decay=1e-6)  # fmt: skip
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(10**6, 500))
    model = LossModule(policy)
    torch.manual_seed(seed)
    losses, times, epoch = [], [], 0
    while len(losses) < steps:
        order = epoch_shard(len(dataset), seed, epoch, 0, 1, batch_size, run)
        for first in range(0, len(order), batch_size):
            if len(losses) == steps:
                break
            start = time.perf_counter()
            batch = dataset.get_batch(order[first : first + batch_size], share_frames=True)
            losses.append(train_step(model, policy, batch, optimizer, scheduler, ema, 1))
            times.append(time.perf_counter() - start)
        epoch += 1
    return {"run": run, "seed": seed, "loss": losses, "step_ms": 1e3 * statistics.median(times)}


def moving_average(values, width: int = 50) -> np.ndarray:
    return np.convolve(values, np.ones(width) / width, mode="valid")


def plot(curves: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for c in curves:
        smooth = moving_average(c["loss"])
        ax.plot(np.arange(len(smooth)) + 50, smooth, label=f"R = {c['run']}, seed {c['seed']}")
    ax.set(xlabel="step", ylabel="loss (50-step moving average)", yscale="log")
    ax.set_title("training loss: runs of R neighbouring windows vs independent (R = 1)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--runs", default="1,4", help="R values, comma-separated")
    parser.add_argument("--control-seed", type=int, help="add R = 1 with this seed")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    _glibc_heap_for_big_tensors(True)
    dataset = PointCloudDataset(args.dataset, val_ratio=0.0)
    jobs = [(int(r), 0) for r in args.runs.split(",")]
    if args.control_seed is not None:
        jobs.append((1, args.control_seed))
    curves = []
    for run, seed in jobs:
        curves.append(curve(dataset, args.steps, run, seed, args.batch_size))
        print(f"R = {run}, seed {seed}: {curves[-1]['step_ms']:.0f} ms / step", flush=True)
    reference = moving_average(curves[0]["loss"])
    print(f"\n{args.dataset}, {args.steps} steps, batch {args.batch_size}, {args.threads} threads")
    print("| R | seed | ms / step | loss, last 100 steps (mean +- s.e.) | max gap of the 50-step "
          "average to the first curve |")  # fmt: skip
    print("|---|---|---|---|---|")
    for c in curves:
        tail = np.array(c["loss"][-100:])
        gap = np.abs(moving_average(c["loss"]) - reference).max()
        c.update(tail_mean=float(tail.mean()), tail_se=float(tail.std(ddof=1) / 10), gap=float(gap))
        print(f"| {c['run']} | {c['seed']} | {c['step_ms']:.0f} | {c['tail_mean']:.4f} +- "
              f"{c['tail_se']:.4f} | {c['gap']:.4f} |")  # fmt: skip
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "curves.json").write_text(json.dumps({"curves": curves}, indent=1) + "\n")
        plot(curves, args.out / "curves.png")


if __name__ == "__main__":
    main()

"""Latency per action chunk of the policy call: DP3's U-Net (255M), the small U-Net (~35.5M) and
FastDP (cold 10 steps, warm 5 and 3 steps), Meta-World shapes, batch 1, warm, one run.

    .venv/bin/python benchmarks/latency.py --threads 1 --out bench_out/latency
    .venv/bin/python benchmarks/latency.py --batch 2   # as `fastdp bench` calls: 2 envs, 1 thread

Each model is built with random weights (the cost does not depend on the values) and a normalizer
fitted on random data of the right shapes. After untimed warm-up calls, the timed calls are
interleaved in rounds (each round calls every model) so that a change in machine load during the
run hits all models alike. Reported: parameters, MACs per chunk (torch.utils.flop_counter, MACs =
FLOPs / 2), wall-clock p50/p95 per `predict_action` call, the process's CPU time per call (p50;
less sensitive to other processes on a shared machine), and p50 ratios against both U-Nets. On
CUDA (when present) the same rows are timed with synchronisation around each call. `--batch B`
calls each model on B observations at once, as an evaluation over B envs does; MACs are then
per call (B chunks).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from fastdp.data import LimitsNormalizer
from fastdp.policy import FastDPPolicy, PolicyConfig
from fastdp.policy.cost import macs_per_chunk
from fastdp.policy.unet import UNET_DOWN_DIMS, UNET_SMALL_DOWN_DIMS

METAWORLD = dict(action_dim=4, agent_pos_dim=9, num_points=512, n_obs_steps=2, horizon=8)
# (label, config overrides, warm start?, DDIM steps, calls per round)
ROWS = [
    ("UNet 255M (DP3)", dict(backbone="unet", unet_down_dims=UNET_DOWN_DIMS), False, 10, 1),
    ("UNet small", dict(backbone="unet", unet_down_dims=UNET_SMALL_DOWN_DIMS), False, 10, 4),
    ("FastDP cold", dict(backbone="mamba"), False, 10, 10),
    ("FastDP warm", dict(backbone="mamba"), True, 5, 10),
    ("FastDP warm", dict(backbone="mamba"), True, 3, 10),
]


def make_normalizer(seed: int = 0) -> LimitsNormalizer:
    rng = np.random.default_rng(seed)
    return LimitsNormalizer.fit(
        {
            "point_cloud": rng.uniform(-1, 1, (4096, 3)),
            "agent_pos": rng.uniform(-1, 1, (256, METAWORLD["agent_pos_dim"])),
            "action": rng.uniform(-1, 1, (256, METAWORLD["action_dim"])),
        }
    )


class Case:
    """One row: a policy, its inputs, and the timings collected so far."""

    def __init__(
        self, label, overrides, warm, steps, calls_per_round, device, normalizer, seed, batch=1
    ):
        torch.manual_seed(seed)
        config = PolicyConfig(**METAWORLD, **overrides)
        self.label, self.warm, self.steps, self.calls_per_round = (
            label,
            warm,
            steps,
            calls_per_round,
        )
        self.name = f"{label} ({'warm' if warm else 'cold'} {steps})"
        self.policy = FastDPPolicy(config, normalizer).to(device).eval()
        g = torch.Generator().manual_seed(seed)
        self.batch = batch
        self.obs = {
            "point_cloud": torch.rand(batch, 2, 512, 3, generator=g).to(device) * 2 - 1,
            "agent_pos": torch.rand(batch, 2, 9, generator=g).to(device) * 2 - 1,
        }
        self.noise = torch.randn(batch, 8, 4, generator=g).to(device)
        prior = (torch.rand(batch, 8, 4, generator=g) * 2 - 1).to(device)
        if warm:
            self.kwargs = {"warm_start": prior, "warmup_steps": steps}
        else:
            self.kwargs = {"num_steps": steps}
        self.device = torch.device(device)
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []

    def call(self) -> None:
        self.policy.predict_action(self.obs, noise=self.noise, **self.kwargs)
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def timed_call(self) -> None:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        self.call()
        self.wall_ms.append((time.perf_counter() - wall0) * 1e3)
        self.cpu_ms.append((time.process_time() - cpu0) * 1e3)

    def summary(self) -> dict:
        macs = macs_per_chunk(self.policy, warm=self.warm, num_steps=self.steps)
        return {
            "model": self.label,
            "start": "warm" if self.warm else "cold",
            "steps": macs["steps"],
            "parameters": sum(p.numel() for p in self.policy.parameters()),
            "batch": self.batch,
            "macs_per_call": macs["total"] * self.batch,  # batch-1 MACs per chunk, B chunks
            "calls": len(self.wall_ms),
            "p50_ms": float(np.percentile(self.wall_ms, 50)),
            "p95_ms": float(np.percentile(self.wall_ms, 95)),
            "cpu_p50_ms": float(np.percentile(self.cpu_ms, 50)),
        }


def run_device(device: str, rounds: int, warmup: int, seed: int, batch: int = 1) -> list[dict]:
    normalizer = make_normalizer(seed)
    cases = [
        Case(*row, device=device, normalizer=normalizer, seed=seed, batch=batch) for row in ROWS
    ]
    for case in cases:
        for _ in range(warmup):
            case.call()
    for _ in range(rounds):
        for case in cases:
            for _ in range(case.calls_per_round):
                case.timed_call()
    results = [case.summary() for case in cases]
    unet, small = results[0]["p50_ms"], results[1]["p50_ms"]
    for r in results:
        r["speedup_vs_unet"] = unet / r["p50_ms"]
        r["speedup_vs_unet_small"] = small / r["p50_ms"]
        r["device"] = device
    return results


def markdown(results: list[dict], meta: dict) -> str:
    lines = [
        f"Latency per policy call, batch {meta['batch']} (one action chunk per observation), "
        f"{meta['threads']} thread(s), {meta['machine']}; "
        f"load average {meta['load_before']} before, {meta['load_after']} after the run.",
        "",
        "| device | model | start | steps | params | MACs/call | p50 ms | p95 ms | CPU p50 ms "
        "| × vs UNet 255M | × vs UNet small | calls |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['device']} | {r['model']} | {r['start']} | {r['steps']} "
            f"| {r['parameters'] / 1e6:.2f}M | {r['macs_per_call'] / 1e6:,.0f}M "
            f"| {r['p50_ms']:.1f} | {r['p95_ms']:.1f} | {r['cpu_p50_ms']:.1f} "
            f"| {r['speedup_vs_unet']:.1f} | {r['speedup_vs_unet_small']:.1f} | {r['calls']} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--rounds", type=int, default=5,
                        help="timed rounds; a round is 1 call of the 255M U-Net, 4 of the small "
                             "one and 10 of each FastDP row (default 5)")  # fmt: skip
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per model first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=1,
                        help="observations per call, as over B envs (default 1)")  # fmt: skip
    parser.add_argument("--no-cuda", action="store_true", help="skip CUDA even when present")
    parser.add_argument("--out", type=Path, default=None,
                        help="write OUT.json and OUT.md (e.g. bench_out/latency)")  # fmt: skip
    args = parser.parse_args()
    if args.batch < 1:
        parser.error(f"--batch must be at least 1, got {args.batch}")

    torch.set_num_threads(args.threads)
    load_before = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() and not args.no_cuda else [])
    results = []
    for device in devices:
        results += run_device(device, args.rounds, args.warmup, args.seed, args.batch)
    meta = {
        "threads": args.threads,
        "batch": args.batch,
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, torch {torch.__version__}"
        + (f", {torch.cuda.get_device_name()}" if "cuda" in devices else ""),
        "load_before": load_before,
        "load_after": ", ".join(f"{x:.1f}" for x in os.getloadavg()),
        "command": "python benchmarks/latency.py "
        + f"--threads {args.threads} --rounds {args.rounds} --batch {args.batch}",
    }
    table = markdown(results, meta)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"meta": meta, "results": results}
        Path(f"{args.out}.json").write_text(json.dumps(payload, indent=2) + "\n")
        Path(f"{args.out}.md").write_text(table)
    assert all(math.isfinite(r["p50_ms"]) for r in results)


if __name__ == "__main__":
    main()

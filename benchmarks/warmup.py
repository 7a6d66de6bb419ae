"""Warm-up ablation on a trained policy: closed-loop success vs policy latency per setting.

    python benchmarks/warmup.py RUN [--prior-run RUN2] [--episodes 20] [--out docs]

Settings: cold 10 steps; warm 5 and 3 steps with prior `history` and `plan`, starting at the
`matched` timestep; warm 5 steps starting at a schedule fraction; and, with --prior-run (a run
trained with `condition_on_prior`), that policy cold and warm. Every setting plays the same
episodes (same seeds, same noise streams). Writes OUT/warmup.md (table), OUT/warmup.json (all
numbers) and OUT/warmup.png (success vs p50 latency). Latency is the policy call alone, per
chunk (batch 1 with --workers 1), after the first calls.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class Setting:
    name: str
    run: str  # "main" or "prior" (the --prior-run policy)
    warmup: bool
    steps: int  # denoising steps per chunk (cold: num_steps; warm: warmup_steps)
    prior: str = "history"
    start: str = "matched"


def settings(fraction: str, with_prior_run: bool) -> list[Setting]:
    from fastdp.deploy.prior import WARMUP_PRIORS

    out = [Setting("cold, 10 steps", "main", False, 10)]
    for prior in WARMUP_PRIORS:
        for steps in (5, 3):
            out.append(Setting(f"warm {prior}, {steps} steps", "main", True, steps, prior))
    out.append(Setting(f"warm history, 5 steps, start {fraction}", "main", True, 5, start=fraction))
    if with_prior_run:
        out.append(Setting("cond. on prior: cold, 10 steps", "prior", False, 10))
        out.append(Setting("cond. on prior: warm history, 5 steps", "prior", True, 5))
        out.append(Setting("cond. on prior: warm plan, 5 steps", "prior", True, 5, "plan"))
    return out


def chunk_policy(policy, setting: Setting, device: str):
    """The runner callable for one setting (the policy rebuilt when the start point changes)."""
    from fastdp.policy import FastDPPolicy, TorchChunkPolicy

    if setting.warmup and setting.start != policy.config.warmup_start:
        config = dataclasses.replace(policy.config, warmup_start=setting.start)
        rebuilt = FastDPPolicy(config, policy.normalizer)
        rebuilt.load_state_dict(policy.state_dict())
        policy = rebuilt.to(device).eval()
    if setting.warmup:
        runner = TorchChunkPolicy(policy, device=device, warmup=True, warmup_steps=setting.steps)
    else:
        runner = TorchChunkPolicy(policy, device=device, warmup=False, num_steps=setting.steps)
    runner.warmup_prior = setting.prior  # the runner builds the prior; the network is unchanged
    return runner


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, torch threads {_torch_threads()}"


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def write_table(rows: list[dict], args, task: str, path: Path) -> None:
    lines = [
        f"Task `{task}`, {args.episodes} episodes per setting (env seeds {args.seed}.."
        f"{args.seed + args.episodes - 1}, the same for every setting), workers {args.workers}.",
        f"Machine: {machine()}. Command: `python benchmarks/warmup.py {' '.join(sys.argv[1:])}`.",
        "Latency: the policy call alone, per chunk"
        + (" (batched over workers)" if args.workers > 1 else ", batch 1")
        + ", after the first 3 calls.",
        "",
        "| setting | success | 95% CI | p50 ms | p95 ms | steps to success |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        steps = row["mean_steps_to_success"]
        lines.append(
            f"| {row['setting']} | {row['n_success']}/{row['episodes']} "
            f"({row['success_rate']:.0%}) | {row['ci95'][0]:.0%}-{row['ci95'][1]:.0%} "
            f"| {row['p50_ms']:.1f} | {row['p95_ms']:.1f} | "
            f"{'-' if steps is None else f'{steps:.0f}'} |"
        )
    path.write_text("\n".join(lines) + "\n")


def write_plot(rows: list[dict], task: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for row in rows:
        rate, (lo, hi) = row["success_rate"], row["ci95"]
        marker = "s" if row["run"] == "prior" else ("o" if row["warmup"] else "x")
        ax.errorbar(
            row["p50_ms"], rate, yerr=[[rate - lo], [hi - rate]], fmt=marker, capsize=3, ms=7,
            label=row["setting"],
        )  # fmt: skip
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))
    ax.set_xlabel("policy latency per chunk, p50 (ms)")
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"warm-up settings on {task}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="trained run (or checkpoint) directory")
    parser.add_argument("--prior-run", help="a second run trained with condition_on_prior")
    parser.add_argument("--env", help="task id (default: the run's task)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="max env steps per episode")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--fraction", default="0.3", help="schedule fraction for the start row")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (latency rows)")
    parser.add_argument("--out", default="docs", help="directory for warmup.md/.json/.png")
    args = parser.parse_args()

    import torch

    from fastdp.policy import FastDPPolicy
    from fastdp.policy.checkpoint import read_run_config
    from fastdp.rollout.evaluate import check_env_fits, evaluate

    torch.set_num_threads(args.threads)
    run_config = read_run_config(args.run)
    task = args.env or run_config.get("task")
    if not task:
        sys.exit("the run names no task; pass --env")
    policies = {"main": FastDPPolicy.from_pretrained(args.run, device=args.device)}
    if args.prior_run:
        policies["prior"] = FastDPPolicy.from_pretrained(args.prior_run, device=args.device)
    env_kwargs = check_env_fits(run_config.get("policy", {}), task)
    rows = []
    for setting in settings(args.fraction, "prior" in policies):
        started = time.perf_counter()
        runner = chunk_policy(policies[setting.run], setting, args.device)
        result = evaluate(
            runner,
            task,
            episodes=args.episodes,
            seed=args.seed,
            workers=args.workers,
            env_kwargs=env_kwargs,
            max_episode_steps=args.steps,
            progress=False,
        )
        lat = result["latency_ms"]
        row = {
            "setting": setting.name,
            **dataclasses.asdict(setting),
            **{k: result[k] for k in ("episodes", "n_success", "success_rate", "ci95")},
            "mean_steps_to_success": result["mean_steps_to_success"],
            "p50_ms": lat["p50"],
            "p95_ms": lat["p95"],
            "latency_ms": lat,
            "n_errors": result["n_errors"],
            "wall_s": time.perf_counter() - started,
        }
        rows.append(row)
        print(
            f"{setting.name:<42} success {row['n_success']:>3}/{row['episodes']:<3} "
            f"p50 {row['p50_ms']:7.1f} ms  p95 {row['p95_ms']:7.1f} ms  ({row['wall_s']:.0f} s)",
            flush=True,
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "warmup.json").write_text(json.dumps({"task": task, "rows": rows}, indent=2) + "\n")
    write_table(rows, args, task, out / "warmup.md")
    write_plot(rows, task, out / "warmup.png")
    print(f"wrote {out / 'warmup.md'}, {out / 'warmup.json'}, {out / 'warmup.png'}")


if __name__ == "__main__":  # the guard matters: eval workers are spawned processes
    main()

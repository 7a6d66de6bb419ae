"""One cell's numbers: a setting evaluated closed loop on a trained run (`evaluate_setting`), the
top-5 score of a run's evaluations during training (`top5_cell`), and what every cell records
about how the run was trained (`recipe`) and where (`machine`)."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

from fastdp.bench.settings import Setting, chunk_policy, training_setting
from fastdp.rollout.stats import wilson_interval

TOP5 = 5  # DP3's protocol: the mean of the best five evaluations during training


def evaluate_setting(
    policy,
    setting: Setting,
    task: str,
    episodes: int,
    seed: int,
    workers: int,
    env_kwargs: dict,
    device: str = "cpu",
    max_episode_steps: int | None = None,
) -> dict:
    """`episodes` closed-loop episodes of `setting` (env seeds seed..seed+episodes-1, the same
    noise streams for every setting); the `final` protocol's cell fields."""
    from fastdp.rollout.evaluate import evaluate

    started = time.perf_counter()
    result = evaluate(
        chunk_policy(policy, setting, device), task, episodes=episodes, seed=seed,
        workers=workers, env_kwargs=env_kwargs, max_episode_steps=max_episode_steps,
        progress=False,
    )  # fmt: skip
    lat = result["latency_ms"]
    return {
        "task": task,
        "setting": setting.name,
        "protocol": "final",
        "episodes": result["episodes"],
        "successes": result["n_success"],
        "success_rate": result["success_rate"],
        "ci95": result["ci95"],
        "latency_p50_ms": lat["p50"],
        "latency_p95_ms": lat["p95"],
        "latency_warm_p50_ms": lat["warm"]["p50"],
        "smoothness": result["smoothness"],
        "mean_steps_to_success": result["mean_steps_to_success"],
        "n_errors": result["n_errors"],
        "outcomes": [e["success"] for e in result["per_episode"]],
        # where each episode stopped making progress (fastdp.rollout.stats.reward_progress)
        "stall_steps": [e["stall_step"] for e in result["per_episode"]],
        "best_rewards": [e["best_reward"] for e in result["per_episode"]],
        "episode_steps": [e["steps"] for e in result["per_episode"]],
        "seed": seed,
        "workers": result["workers"],
        "wall_s": time.perf_counter() - started,
        **dataclasses.asdict(setting),
    }


def top5_cell(run: Path) -> dict:
    """DP3's score of a trained run: the best five of its evaluations during training, pooled.

    `successes` / `episodes` count the episodes of those five evaluations, so `success_rate` is
    their mean; `ci95` is the Wilson interval of the pooled count (optimistic: the five were
    picked as the best). `evaluations` lists every evaluation (epoch, success rate), `losses`
    every epoch's (epoch, training loss).
    """
    from fastdp.training.loop import protocol_score
    from fastdp.training.run_io import read_metrics

    config = json.loads((run / "config.json").read_text())
    per_eval = int(config["train"]["eval_episodes"])
    records = read_metrics(run / "metrics.jsonl")
    evals = [
        {"epoch": r["epoch"], "success_rate": r["success_rate"]}
        for r in records
        if r.get("success_rate") is not None
    ]
    if not evals:
        raise RuntimeError(f"{run} recorded no evaluations during training (eval_every 0?)")
    best = sorted((e["success_rate"] for e in evals), reverse=True)[:TOP5]
    successes = int(round(sum(rate * per_eval for rate in best)))
    episodes = per_eval * len(best)
    return {
        "setting": training_setting(config["policy"]),
        "protocol": "top5",
        "episodes": episodes,
        "successes": successes,
        "success_rate": protocol_score([e["success_rate"] for e in evals]),
        "ci95": list(wilson_interval(successes, episodes)),
        "latency_p50_ms": None,
        "evaluations": evals,
        # the training curve travels with bench.json: runs/ is not committed
        "losses": [[r["epoch"], round(r["loss"], 6)] for r in records if "loss" in r],
        "eval_episodes": per_eval,
        "eval_seed": int(config["train"]["eval_seed"]),
    }


def recipe(run: Path) -> dict:
    """How the run was trained: its train config, epochs/steps/minutes done, dataset episodes."""
    from fastdp.policy import read_run_config

    config = read_run_config(run)
    summary_path = run / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    keep = ("epochs", "steps", "time_s", "samples_per_s", "stopped")
    return {
        "train": config.get("train"),
        "dataset": config.get("dataset"),
        "demonstrations": _demonstrations(config.get("dataset")),
        "trained": {k: summary.get(k) for k in keep},
    }


def _demonstrations(dataset: str | None) -> dict | None:
    """Which collection attempts (and their env seeds) the dataset kept: datasets are not
    committed, and two machines can keep different attempts of the same seeds."""
    from fastdp.data.replay_buffer import ReplayBuffer
    from fastdp.errors import FastDPError

    try:
        attrs = ReplayBuffer.open(dataset).attrs if dataset else {}
    except FastDPError:  # open's one error type; a moved dataset: the cell is still worth keeping
        return None
    if "episode_attempts" not in attrs:
        return None
    return {k: attrs.get(k) for k in ("episode_attempts", "episode_seeds", "next_attempt")}


def machine() -> str:
    """The CPU model, family and vector width, and the logical CPU count (a note beside every
    absolute time; two VMs that both say "AMD EPYC" can be different generations, whose float
    results and speeds differ)."""
    try:
        cpu = describe_cpu(Path("/proc/cpuinfo").read_text())
    except OSError:
        cpu = ""
    return f"{cpu or platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs"


def describe_cpu(cpuinfo: str) -> str:
    """`model name (family F model M, avx512|avx2)` from the text of /proc/cpuinfo (its first
    processor); the parts it lacks are left out, "" when it has no model name."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break  # the end of the first processor's block
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name", "")
    if not name:
        return ""
    flags = fields.get("flags", "").split()
    width = next((f for f in ("avx512f", "avx2") if f in flags), None)
    parts = []
    if "cpu family" in fields:
        parts.append(f"family {fields['cpu family']} model {fields.get('model', '?')}")
    if width:
        parts.append(width.removesuffix("f"))
    return f"{name} ({', '.join(parts)})" if parts else name

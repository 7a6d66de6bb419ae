"""The Adroit MPC expert: success over seeded episodes, planning time per env step, speed.

    python benchmarks/adroit_expert.py [--tasks door relocate hammer pen] [--episodes 20]
                                       [--seed 0] [--expert-config KEY=VALUE ...]
                                       [--out benchmarks/results/adroit_expert.json]

Episode `i` of a task uses the seed `fastdp collect --seed SEED` gives attempt `i`, so the
successes here are the ones a collection with the same seed keeps. Episodes run the full task
length in the state-only env (no point clouds rendered: this measures the expert). Columns:
success (episodes whose env success flag was ever true), planning ms per env step (median and
90th percentile of `expert.act`), env steps/s and seconds per episode (planning + physics).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from fastdp.envs import make_env, make_expert
from fastdp.sources.collect import attempt_seed


def run_task(task: str, episodes: int, seed: int, settings: dict) -> dict:
    env = make_env(task, obs="state")
    expert = make_expert(task, settings)
    success, seconds, first_success = [], [], []
    steps = 0
    for i in range(episodes):
        episode_seed = attempt_seed(seed, i)
        start = time.perf_counter()
        _, info = env.reset(seed=episode_seed)
        expert.reset(episode_seed)
        done, ok, first = False, False, None
        t = 0
        while not done:
            _, _, terminated, truncated, info = env.step(expert.act(info["full_state"]))
            if info["success"] and first is None:
                first = t
            ok = ok or info["success"]
            done, t = terminated or truncated, t + 1
        steps += t
        seconds.append(time.perf_counter() - start)
        success.append(bool(ok))
        first_success.append(first)
        print(f"  {task} episode {i}: success={ok} first={first} {seconds[-1]:.1f}s", flush=True)
    plan_ms = 1e3 * np.asarray(expert.plan_seconds)
    config = expert.config
    expert.close()
    env.close()
    return {
        "task": task,
        "episodes": episodes,
        "successes": int(sum(success)),
        "success_rate": float(np.mean(success)),
        "first_success_step": first_success,
        "plan_ms_median": float(np.median(plan_ms)),
        "plan_ms_p90": float(np.percentile(plan_ms, 90)),
        "env_steps_per_s": steps / sum(seconds),
        "episode_s": float(np.mean(seconds)),
        "expert_config": {k: getattr(config, k) for k in config.__dataclass_fields__},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["door", "relocate", "hammer", "pen"])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--expert-config", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/adroit_expert.json"))
    args = parser.parse_args()
    settings = dict(item.split("=", 1) for item in args.expert_config)
    rows = [run_task(f"adroit/{t}", args.episodes, args.seed, settings) for t in args.tasks]
    print(f"\n{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end")
    print(
        "| task | episodes | success | planning ms/step (median, p90) | env steps/s | s/episode |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r['episodes']} | {r['successes']}/{r['episodes']} "
            f"({100 * r['success_rate']:.0f}%) | {r['plan_ms_median']:.0f}, {r['plan_ms_p90']:.0f} "
            f"| {r['env_steps_per_s']:.1f} | {r['episode_s']:.0f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "load_average": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()

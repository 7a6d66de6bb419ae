"""The Adroit MPC expert: success over seeded episodes, planning time per env step, speed.

    python benchmarks/adroit_expert.py [--tasks door relocate hammer pen] [--episodes 20]
                                       [--seed 0] [--expert-config KEY=VALUE ...] [--workers 2]
                                       [--full-length] [--stages]
                                       [--out benchmarks/results/adroit_expert.json]

Episode `i` of a task uses the seed `fastdp collect --seed SEED` gives attempt `i`, so the
successes here are the ones a collection with the same seed keeps. Episodes run in the
state-only env (no point clouds rendered: this measures the expert) and stop at the env's first
success, which is what success is scored on (the expert's actions up to that step are the same
either way); `--full-length` runs the task's whole length, as `fastdp collect` does. `--workers`
runs episodes in that many processes, each expert planning on one thread (as `fastdp collect
--workers` does). Columns: success (episodes whose env success flag was ever true), planning ms
per env step (median and 90th percentile of `expert.act`, a restart search left out), env
steps/s of one worker and seconds per episode (planning, search and physics, to first success
or the end), action roughness (1 - lag-1
autocorrelation of the executed actions, `action_roughness.py`) and, with `restarts`, the
seconds per episode of the private episodes played before it (the JSON has which restart each
episode played and whether the live episode repeated it). `--stages` also reads, for door,
hammer and pen, each episode's stages from its physics states (`adroit_failures.STAGES`: e.g.
hammer's closest palm-handle distance, highest lift, closest head-nail and nail-goal distances)
and prints how many failed episodes reached each (`adroit_failures.stage_counts`).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
from action_roughness import roughness  # this folder's scripts
from adroit_failures import STAGES, _probe, stage_counts, stages_of

from fastdp.envs import make_env, make_expert
from fastdp.envs.mpc import physics_state
from fastdp.sources.collect import attempt_seed

_WORKER: dict = {}  # one env and expert per (task, settings) in each worker process


def run_episode(task: str, settings: dict, seed: int, full_length: bool, stages: bool) -> dict:
    """One seeded expert episode; its success, first success step, time and planning times
    (and with `stages`, the values of adroit_failures.STAGES along it)."""
    key = (task, json.dumps(settings, sort_keys=True))
    if key not in _WORKER:
        _WORKER.clear()
        _WORKER[key] = (make_env(task, obs="state"), make_expert(task, settings))
    env, expert = _WORKER[key]
    start, planned = time.perf_counter(), len(expert.plan_seconds)
    searched = len(expert.search_seconds)
    _, info = env.reset(seed=seed)
    expert.reset(seed)
    done, first, t = False, None, 0
    sim = env.unwrapped
    name = task.split("/")[1]
    read = stages and name in STAGES
    states, actions = [physics_state(sim.model, sim.data)] if read else [], []
    while not done:
        actions.append(expert.act(info["full_state"]))
        _, _, terminated, truncated, info = env.step(actions[-1])
        if read:
            states.append(physics_state(sim.model, sim.data))
        if info["success"] and first is None:
            first = t
        t += 1
        done = terminated or truncated or (first is not None and not full_length)
    config = expert.config
    return {
        "stages": stages_of(name, _probe(name, sim.model), np.stack(states)) if read else None,
        "success": first is not None,
        "first_success_step": first,
        "steps": t,
        "roughness": roughness(np.stack(actions)),
        "seconds": time.perf_counter() - start,
        "plan_seconds": expert.plan_seconds[planned:],
        "search_seconds": float(sum(expert.search_seconds[searched:])),
        "search_log": list(expert.search_log),
        "expert_config": {k: getattr(config, k) for k in config.__dataclass_fields__},
    }


def _played(log: list[dict], success: bool) -> int | None:
    """The restart whose episode succeeded (without restarts: 0, the live episode's own noise
    stream), None if none did."""
    if not log:
        return 0 if success else None
    return log[-1]["restart"] if log[-1]["success_step"] is not None else None


def _steps_to(first: int | None) -> int | None:
    """Env steps played up to and with the first success (`first` is that step's index)."""
    return None if first is None else first + 1


def run_task(
    task: str, episodes: int, seed: int, settings: dict, pool, full_length: bool, stages: bool
):
    futures = [
        pool.submit(run_episode, task, settings, attempt_seed(seed, i), full_length, stages)
        for i in range(episodes)
    ]
    results = []
    for i, future in enumerate(futures):
        r = future.result()
        results.append(r)
        print(f"  {task} episode {i}: success={r['success']} first={r['first_success_step']} "
              f"{r['seconds']:.1f}s", flush=True)  # fmt: skip
    plan_ms = 1e3 * np.concatenate([r["plan_seconds"] for r in results])
    seconds = [r["seconds"] for r in results]
    logs = [r["search_log"] for r in results]
    return {
        "task": task,
        "episodes": episodes,
        "successes": int(sum(r["success"] for r in results)),
        "success_rate": float(np.mean([r["success"] for r in results])),
        "first_success_step": [r["first_success_step"] for r in results],
        "stopped_at_success": not full_length,
        "plan_ms_median": float(np.median(plan_ms)),
        "plan_ms_p90": float(np.percentile(plan_ms, 90)),
        "env_steps_per_s": sum(r["steps"] for r in results) / sum(seconds),
        "episode_s": float(np.mean(seconds)),
        "action_roughness": float(np.nanmean([r["roughness"] for r in results])),
        # with restarts: seconds of private episodes per episode, the restart each episode
        # played (None: none succeeded privately), and whether the live episode's success
        # step is the one its private search found
        "search_s": float(np.mean([r["search_seconds"] for r in results])),
        "restart_played": [
            _played(log, r["success"]) for log, r in zip(logs, results, strict=True)
        ],
        "search_repeated": [
            not log or log[-1]["success_step"] == _steps_to(r["first_success_step"])
            for log, r in zip(logs, results, strict=True)
        ],
        "expert_config": results[0]["expert_config"],
        "stages": [r["stages"] for r in results],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["door", "relocate", "hammer", "pen"])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--expert-config", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--full-length", action="store_true", help="do not stop at success")
    parser.add_argument("--stages", action="store_true", help="read the episodes' stages")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/adroit_expert.json"))
    args = parser.parse_args()
    settings = {"threads": "1"} | dict(item.split("=", 1) for item in args.expert_config)
    flags = (args.full_length, args.stages)
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        rows = [
            run_task(f"adroit/{t}", args.episodes, args.seed, settings, pool, *flags)
            for t in args.tasks
        ]
    print(f"\n{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end")
    print(
        "| task | episodes | success | planning ms/step (median, p90) | env steps/s | s/episode "
        "| action roughness | search s/episode |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r['episodes']} | {r['successes']}/{r['episodes']} "
            f"({100 * r['success_rate']:.0f}%) | {r['plan_ms_median']:.0f}, {r['plan_ms_p90']:.0f} "
            f"| {r['env_steps_per_s']:.1f} | {r['episode_s']:.0f} | {r['action_roughness']:.3f} "
            f"| {r['search_s']:.1f} |"
        )
    for r in rows:
        if r["stages"][0] is None:
            continue
        pairs = zip(r["stages"], r["first_success_step"], strict=True)
        failed = [st for st, first in pairs if first is None]
        print(f"\n{r['task']}: stages reached by the {len(failed)} failed episodes")
        for key, value in stage_counts(r["task"].split("/")[1], failed).items():
            print(f"  {key}: {value}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    record = {"rows": rows, "workers": args.workers, "load_average": os.getloadavg()}
    args.out.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()

"""Collection speed: env steps/s with 512-point clouds, and where each step's time goes.

    python benchmarks/collect.py [--task metaworld/assembly] [--steps 200] [--episodes 6]
                                 [--workers 1 2] [--out result.json]

Part 1 times the pieces of one step on one env (physics + expert, depth render, back-projection
+ crop, FPS). Part 2 runs the real `fastdp.sources.collect.collect` (full 200-step episodes, kept
whatever the outcome) with each worker count and reports env steps/s: overall (including worker
start-up) and steady (from the first committed episode to the last).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from fastdp.envs import make_env, make_expert
from fastdp.envs.pointcloud import crop_mask, depth_to_world, sample_indices
from fastdp.sources.collect import CollectConfig, collect


def time_step_parts(task: str, steps: int, num_points: int) -> dict[str, float]:
    """Mean milliseconds per step of each part of the point-cloud observation."""
    env = make_env(task, num_points=num_points)
    expert = make_expert(task)
    _, info = env.reset(seed=0)
    inner = env.env  # the Meta-World task env under the point-cloud wrapper
    data = inner.unwrapped.data
    totals = dict.fromkeys(["physics+expert", "render depth", "back-projection+crop", "fps"], 0.0)
    rng = np.random.default_rng(0)
    for _ in range(10):  # warm-up: llvmpipe compiles its shaders on the first frames
        env.render_depth()
    for _ in range(steps):
        t0 = time.perf_counter()
        _, _, terminated, truncated, info = inner.step(expert.act(info["full_state"]))
        t1 = time.perf_counter()
        depth = env.render_depth().reshape(-1)
        t2 = time.perf_counter()
        cam_mat = data.cam_xmat[env.camera_id].reshape(3, 3)
        xyz = depth_to_world(depth, env._rays, data.cam_xpos[env.camera_id], cam_mat)
        points = xyz[(depth < env._far) & crop_mask(xyz, *env.crop)]
        t3 = time.perf_counter()
        sample_indices(points, num_points, "fps", rng)
        t4 = time.perf_counter()
        for key, dt in zip(totals, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            totals[key] += dt
        if terminated or truncated:
            _, info = inner.reset()
    env.close()
    parts = {key: 1e3 * value / steps for key, value in totals.items()}
    parts["sum"] = sum(parts.values())
    parts["points after crop (last step)"] = float(len(points))
    return parts


def time_collect(task: str, episodes: int, workers: int, num_points: int) -> dict[str, float]:
    """Env steps/s of a real collection run with `workers` processes."""
    commits: list[tuple[float, int]] = []
    with tempfile.TemporaryDirectory() as tmp:
        config = CollectConfig(
            task=task,
            episodes=episodes,
            out=Path(tmp) / "bench.zarr",
            num_points=num_points,
            keep_failures=True,
            workers=workers,
        )
        start = time.perf_counter()
        result = collect(
            config, on_progress=lambda p: commits.append((time.perf_counter(), p.steps))
        )
        wall = time.perf_counter() - start
    commits = [c for c in commits if c[1] > 0]
    (t_first, s_first), (t_last, s_last) = commits[0], commits[-1]
    steady = (s_last - s_first) / (t_last - t_first) if t_last > t_first else float("nan")
    return {
        "workers": workers,
        "episodes": result.kept,
        "steps": result.steps,
        "wall_s": wall,
        "steps_per_s": result.steps / wall,
        "steady_steps_per_s": steady,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="metaworld/assembly")
    parser.add_argument("--steps", type=int, default=200, help="steps for the per-part timing")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per collection run")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--num-points", type=int, default=512)
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args()

    parts = time_step_parts(args.task, args.steps, args.num_points)
    print(
        f"\nper-step time, {args.task}, {args.num_points} points, 128x128 depth, {args.steps} steps"
    )
    print(f"{'part':<32}{'ms/step':>10}")
    for key, value in parts.items():
        print(
            f"{key:<32}{value:>10.2f}"
            if key != "points after crop (last step)"
            else f"{key:<32}{value:>10.0f}"
        )

    runs = [time_collect(args.task, args.episodes, w, args.num_points) for w in args.workers]
    print(f"\ncollection, {args.task}, {args.episodes} episodes x 200 steps")
    print(f"{'workers':>8}{'steps':>8}{'wall s':>9}{'steps/s':>10}{'steady steps/s':>16}")
    for run in runs:
        print(
            f"{run['workers']:>8}{run['steps']:>8}{run['wall_s']:>9.1f}{run['steps_per_s']:>10.1f}"
            f"{run['steady_steps_per_s']:>16.1f}"
        )
    load = os.getloadavg()
    print(
        f"\nmachine: {os.cpu_count()} CPUs, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )
    if args.out:
        args.out.write_text(
            json.dumps(
                {
                    "task": args.task,
                    "num_points": args.num_points,
                    "step_parts_ms": parts,
                    "collect": runs,
                    "cpus": os.cpu_count(),
                    "loadavg": load,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()

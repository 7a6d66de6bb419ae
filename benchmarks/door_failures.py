"""Where a door policy's closed-loop episodes fail: reached the handle, turned the latch, opened
the hinge?

    python benchmarks/door_failures.py RUN [--episodes 20] [--seed 0] [--setting cold-10]
                                       [--workers 2] [--threads 1] [--out results.json]

Plays the episodes as `fastdp eval` does (env seeds SEED, SEED + 1, ...: the bench's `final`
episodes with its default eval seed 0), then replays each episode's executed actions in the
state-only env with the same seed (deterministic physics, so the replay is the same episode: the
script checks that every replay's success flag matches) and reads, over the episode, the closest
palm-handle distance and the largest latch and hinge angles (success: hinge >= 1.35 rad).
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np


def replay_stages(seed: int, actions: list[np.ndarray]) -> dict:
    """Palm-handle distance (min), latch and hinge angles (max) of one replayed episode."""
    from fastdp.envs import make_env
    from fastdp.envs.adroit_costs import Probe

    env = make_env("adroit/door", obs="state")
    env.reset(seed=seed)
    model, data = env.unwrapped.model, env.unwrapped.data
    names = Probe(model, sites=("S_grasp", "S_handle"), joints=("latch", "door_hinge"))
    site, joint = names.site_ids, names.joint_qpos  # the ids the door cost reads
    stages = {"reach_min": np.inf, "latch_max": 0.0, "hinge_max": 0.0, "success": False}
    for action in actions:
        _, _, _, _, info = env.step(action)
        stages["success"] |= bool(info.get("success", False))
        reach = np.linalg.norm(data.site_xpos[site["S_grasp"]] - data.site_xpos[site["S_handle"]])
        stages["reach_min"] = min(stages["reach_min"], float(reach))
        stages["latch_max"] = max(stages["latch_max"], float(data.qpos[joint["latch"]]))
        stages["hinge_max"] = max(stages["hinge_max"], float(data.qpos[joint["door_hinge"]]))
    env.close()
    return stages


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a door run (or checkpoint) directory")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="env seed of the first episode")
    parser.add_argument("--setting", default="cold-10", help="inference setting (bench grammar)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the bench's: 1)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    import torch

    from fastdp.bench.settings import chunk_policy, parse_setting
    from fastdp.envs import make_env
    from fastdp.policy import FastDPPolicy
    from fastdp.rollout.runner import ChunkEnvFactory, run_episodes

    torch.set_num_threads(args.threads)  # the summation order, hence the episodes, depend on it
    policy = FastDPPolicy.from_pretrained(args.run, device="cpu")
    cfg = policy.config
    factory = ChunkEnvFactory(
        make_base=functools.partial(make_env, "adroit/door"), n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps, max_episode_steps=200,
    )  # fmt: skip
    runner = chunk_policy(policy, parse_setting(args.setting), "cpu")
    results, _ = run_episodes(runner, factory, args.episodes, seed=args.seed, workers=args.workers)
    rows = []
    for result in results:
        stages = replay_stages(result.seed, result.actions)
        if stages["success"] != result.success:
            raise SystemExit(f"episode seed {result.seed}: the replay is not the same episode")
        rows.append({"seed": result.seed, **stages})
    failed = [r for r in rows if not r["success"]]
    summary = {
        "run": str(args.run), "setting": args.setting, "episodes": len(rows),
        "successes": len(rows) - len(failed), "failed": len(failed),
        "failed_reached_5cm": sum(r["reach_min"] < 0.05 for r in failed),
        "failed_latch_turned": sum(r["latch_max"] >= 1.3 for r in failed),
        "failed_hinge_below_0.25": sum(r["hinge_max"] < 0.25 for r in failed),
        "failed_hinge_0.5_to_1.35": sum(0.5 <= r["hinge_max"] < 1.35 for r in failed),
        "episodes_detail": rows,
    }  # fmt: skip
    for key, value in summary.items():
        if key != "episodes_detail":
            print(f"{key:<26} {value}")
    if args.out:
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


if __name__ == "__main__":
    main()

"""How fragile an Adroit dataset's demonstrations are: replay them open loop with perturbed actions.

    python benchmarks/open_loop_replay.py DATASET.zarr [--variants none smooth-3 noise-0.05 ...]
                                          [--out results.json]

Each demonstration is replayed in the state-only env from its recorded seed (the same scene), with
its recorded actions changed by each variant, and the task's stages are read along the replay as
`benchmarks/adroit_failures.py` reads them (door: palm-handle, latch, hinge; ...). A Meta-World
dataset is replayed the same way, with its success only (the contrast: scripted experts):

- `none`: the recorded actions as they are (the check: every kept demonstration succeeds again);
- `smooth-W`: a centred moving average over W steps (shorter at the episode's ends): the same
  motion without its fastest changes, as an imitation policy tends to produce it;
- `noise-S`: plus Gaussian noise of std S (normalized action units, clipped to [-1, 1]), fixed
  seed: a perturbation of a chosen size that is not low-pass.

A closed-loop expert corrects such perturbations by replanning; an open-loop replay cannot, so the
share of replays that still succeed says how much a policy has to correct along the way.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from adroit_failures import STAGES, replay_stages, stage_counts


def smooth(actions: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of (T, A) actions over `window` steps (shorter at the ends)."""
    half = window // 2
    return np.stack(
        [actions[max(0, t - half) : t + half + 1].mean(axis=0) for t in range(len(actions))]
    )


def perturb(actions: np.ndarray, variant: str, rng: np.random.Generator) -> np.ndarray:
    kind, _, value = variant.partition("-")
    if kind == "none":
        return actions
    if kind == "smooth":
        return smooth(actions, int(value))
    if kind == "noise":
        return np.clip(actions + rng.normal(0.0, float(value), actions.shape), -1.0, 1.0)
    raise SystemExit(f"unknown variant '{variant}': use none, smooth-W or noise-S")


def _replay_success(task_id: str):
    """replay_stages' counterpart for a non-Adroit task: {"success"} of one replayed episode."""
    from fastdp.envs import make_env

    env = make_env(task_id, obs="state")

    def replay(_task: str, seed: int, actions: list[np.ndarray]) -> dict:
        env.reset(seed=seed)
        success = False
        for action in actions:
            _, _, terminated, truncated, info = env.step(action)
            success |= bool(info.get("success", False))
            if terminated or truncated:
                break
        return {"success": success}

    return replay


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path, help="an Adroit dataset from fastdp collect")
    parser.add_argument(
        "--variants", nargs="+", default=["none", "smooth-3", "smooth-5", "noise-0.05"]
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise variants")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    from fastdp.data import ReplayBuffer
    from fastdp.errors import FastDPError

    try:
        buffer = ReplayBuffer.open(args.dataset)
    except FastDPError as exc:
        raise SystemExit(f"error: {exc}") from None
    attrs = buffer.attrs
    task_id = str(attrs.get("task", ""))
    task = task_id.removeprefix("adroit/")
    if "episode_seeds" not in attrs or (task_id.startswith("adroit/") and task not in STAGES):
        raise SystemExit(f"{args.dataset} is not a dataset made by fastdp collect")
    replay = replay_stages if task_id.startswith("adroit/") else _replay_success(task_id)
    episodes = np.split(buffer["action"].astype(np.float64), buffer.episode_ends[:-1])
    summary: dict = {"dataset": str(args.dataset), "task": attrs["task"], "variants": {}}
    for variant in args.variants:
        rng = np.random.default_rng(args.seed)
        rows, change = [], []
        for actions, seed in zip(episodes, attrs["episode_seeds"], strict=False):
            changed = perturb(actions, variant, rng)
            change.append(float(np.std(changed - actions)))
            rows.append(replay(task, int(seed), list(changed.astype(np.float32))))
        counts = stage_counts(task, rows) if task in STAGES else {}
        summary["variants"][variant] = {
            "successes": sum(r["success"] for r in rows),
            "episodes": len(rows),
            "change_std": float(np.mean(change)),  # of the actions, mean over episodes
            **counts,
            "episodes_detail": rows,
        }
        shown = ", ".join(f"{k} {v}" for k, v in counts.items())
        successes = summary["variants"][variant]["successes"]
        print(f"{variant:<12} change {np.mean(change):.3f} success {successes}/{len(rows)} {shown}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


if __name__ == "__main__":
    main()

"""Hammer demonstrations of one grasp only: the first N episodes of a dataset in which the thumb
holds the hammer, written as a new dataset.

    python benchmarks/hammer_grasp_demos.py SOURCE.zarr --out DEST.zarr [--episodes 10]
                                            [--thumb-steps 15] [--reach 0.05]

The MPC expert lifts the hammer in two ways (benchmarks/adroit_failures.py, docs/adroit.md): the
palm on the handle with the thumb round it, or the palm about 7 cm away with the fingertips hooked
under the handle or neck. This keeps an episode when the hammer is held with the thumb on it for
at least `--thumb-steps` steps and the palm came within `--reach` m of the handle, and prints
every episode's grasp. The output keeps the source's attributes (task, camera, expert settings)
with its episode lists (seeds, attempts, success) cut to the kept episodes, and names the source
and the kept episodes in `selected_from` / `selected_episodes`, so `fastdp bench` reuses it as a
collected dataset of N episodes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adroit_failures import demo_stages

from fastdp.data import ReplayBuffer
from fastdp.errors import FastDPError

EPISODE_LISTS = ("episode_seeds", "episode_attempts", "episode_success")


def thumb_grasps(stages: list[dict], thumb_steps: int, reach: float) -> list[int]:
    """Indices of the episodes held with the thumb."""
    return [
        i
        for i, row in enumerate(stages)
        if row["thumb_steps"] >= thumb_steps and row["reach_min"] < reach
    ]


def main(argv=None) -> list[int]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="a hammer dataset with full_state")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=10, help="episodes to keep")
    parser.add_argument("--thumb-steps", type=int, default=15)
    parser.add_argument("--reach", type=float, default=0.05, help="closest palm-handle, m")
    args = parser.parse_args(argv)

    source = ReplayBuffer.open(args.source)
    if source.attrs.get("task") != "adroit/hammer":
        raise SystemExit(f"{args.source} is a dataset of {source.attrs.get('task')}, not hammer")
    stages = demo_stages("hammer", args.source)
    kept = thumb_grasps(stages, args.thumb_steps, args.reach)
    for i, row in enumerate(stages):
        mark = "kept" if i in kept[: args.episodes] else ("thumb" if i in kept else "-")
        print(
            f"episode {i:3d}  palm-handle {row['reach_min']:.3f} m  held {row['held_steps']:3.0f}"
            f"  with thumb {row['thumb_steps']:3.0f}  flexion {row['flexion_near']:.2f}  {mark}"
        )
    print(f"{len(kept)} of {len(stages)} episodes held with the thumb")
    if len(kept) < args.episodes:
        raise SystemExit(f"only {len(kept)} thumb grasps, {args.episodes} asked for")
    kept = kept[: args.episodes]
    attrs = dict(source.attrs)
    attrs.pop("fastdp_version", None)
    for key in EPISODE_LISTS:
        if key in attrs:
            attrs[key] = [attrs[key][i] for i in kept]
    attrs |= {"selected_from": str(args.source), "selected_episodes": kept}
    dest = ReplayBuffer.create(args.out, attrs=attrs)
    for i in kept:
        dest.append_episode(source.get_episode(i))
    print(f"wrote {args.out}: episodes {kept} of {args.source}")
    return kept


if __name__ == "__main__":
    try:
        main()
    except FastDPError as error:  # a wrong path, a dataset without full_state, an existing --out
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)

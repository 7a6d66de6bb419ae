"""Pen: a bench cell's successes by how far the pen must turn to its goal.

    python benchmarks/pen_turns.py benchmarks/results/paper-adroit/bench.json:pen__fastdp__s0 \
        benchmarks/results/paper-adroit-pen-restarts/bench.json [--setting cold-10] \
        [--demos DATASET.zarr ...]

For each BENCH_JSON[:RUN] (RUN: one run of that bench, default its only pen run), the `final`
cell of `--setting` is split by the cosine between the pen's axis and the goal's axis at the
episode's reset (episode j of a cell with eval_seed s is env seed s + j, as `fastdp eval` plays
it): below -0.35 (a turn of more than 110 degrees), -0.35 to 0.25, and 0.25 and above. `--demos`
prints the same cosine for each demonstration of a pen dataset (its recorded episode seeds).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import zarr

from fastdp.envs import make_env
from fastdp.envs.adroit_costs import pen_orientation, task_cost
from fastdp.envs.mpc import physics_state

BINS = ((-1.01, -0.35), (-0.35, 0.25), (0.25, 1.01))


def start_cosine(env, probe, seed: int) -> float:
    """Cosine between the pen's and the goal's axes right after `env.reset(seed=seed)`."""
    env.reset(seed=int(seed))
    sim = env.unwrapped
    pen, goal = pen_orientation(probe.read(physics_state(sim.model, sim.data)[None, None]))
    return float(np.sum(pen * goal, axis=-1).ravel()[0])


def pick_cell(path: str, run: str | None, setting: str) -> dict:
    cells = [
        c
        for c in json.loads(open(path).read())["cells"]
        if c["task"] == "adroit/pen" and c["protocol"] == "final" and c["setting"] == setting
    ]
    if run is not None:
        cells = [c for c in cells if c["run"] == run]
    if len(cells) != 1:
        runs = sorted({c["run"] for c in cells})
        raise SystemExit(f"{path}: {len(cells)} pen {setting} final cells; name one run of {runs}")
    return cells[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cells", nargs="*", metavar="BENCH_JSON[:RUN]")
    parser.add_argument("--setting", default="cold-10")
    parser.add_argument("--demos", nargs="*", default=[], metavar="DATASET")
    args = parser.parse_args()
    env = make_env("adroit/pen", obs="state")
    _, probe, _ = task_cost("pen", env.unwrapped.model, 0.0)  # one probe for every reset
    header = " | ".join(f"start cosine {lo:+.2f} to {hi:+.2f}" for lo, hi in BINS)
    print(f"| cell | successes | {header} |")
    print("|---|---|" + "---|" * len(BINS))
    for item in args.cells:
        path, _, run = item.partition(":")
        cell = pick_cell(path, run or None, args.setting)
        outcomes = np.asarray(cell["outcomes"], dtype=bool)
        first = int(cell["eval_seed"])
        cosines = np.array([start_cosine(env, probe, first + j) for j in range(len(outcomes))])
        parts = []
        for lo, hi in BINS:
            inside = (cosines >= lo) & (cosines < hi)
            parts.append(f"{int(outcomes[inside].sum())}/{int(inside.sum())}")
        print(f"| {item} | {int(outcomes.sum())}/{len(outcomes)} | {' | '.join(parts)} |")
    for dataset in args.demos:
        seeds = zarr.open(dataset, mode="r").attrs["episode_seeds"]
        cosines = sorted(round(start_cosine(env, probe, s), 2) for s in seeds)
        print(f"{dataset}: start cosines of its {len(seeds)} demonstrations {cosines}")
    env.close()


if __name__ == "__main__":
    main()

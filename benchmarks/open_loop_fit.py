"""Open-loop fit of a trained policy: how close its chunks are to the expert's, on the
demonstrations it was trained on and on held-out ones from the same expert.

    python benchmarks/open_loop_fit.py RUN DATA [DATA ...] [--settings cold-10 warm-history-5~0.3]
                                       [--windows 256] [--seed 0] [--out results.json]

For each dataset and inference setting: `mse`, the mean squared error of the predicted chunk
against the demonstrated one in normalized action units ([-1, 1] per dimension, the policy's
normalizer), over the fastdp.bench.probe windows (evenly spaced steps with a whole history prior,
the same noise for every setting); `rel`, that error over the variance of the dataset's
normalized actions (1.0: no better than always answering the mean action); `repeat`, the error of
repeating the last T_p executed actions instead (the history prior: what a policy that only
continues the motion would get). A policy that fits its training windows (small `rel`) but not
held-out ones (`rel` near or above 1, worse than `repeat`) has memorized its demonstrations
rather than learned the expert's response to the observation. Collect held-out episodes with
another seed: `fastdp collect TASK --episodes 3 --seed 4242 --out heldout.zarr`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def fit_rows(run: Path, data: Path, settings: list[str], windows: int, seed: int) -> list[dict]:
    from fastdp.bench.probe import probe_run
    from fastdp.data.dataset import PointCloudDataset
    from fastdp.policy import FastDPPolicy

    policy = FastDPPolicy.from_pretrained(run, device="cpu")
    cfg = policy.config
    dataset = PointCloudDataset(
        data, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, val_ratio=0.0,
        num_points=cfg.num_points, use_rgb=cfg.use_rgb,
    )  # fmt: skip
    actions = dataset.get_batch(np.arange(len(dataset)))["action"].numpy()
    normalized = np.asarray(policy.normalizer.normalize("action", actions))
    variance = float(np.mean(normalized.reshape(-1, normalized.shape[-1]).var(axis=0)))
    rows = []
    for cell in probe_run(run, data, settings, windows, seed):
        rows.append({
            "run": str(run), "data": str(data), "episodes": int(len(dataset.episode_ends)),
            "setting": cell["setting"], "windows": cell["episodes"], "mse": cell["mse"],
            "mse_executed": cell["mse_executed"], "action_variance": variance,
            "rel": cell["mse"] / variance, "repeat": cell["prior_mse"],
        })  # fmt: skip
    return rows


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a trained run (or checkpoint) directory")
    parser.add_argument("data", type=Path, nargs="+", help="replay buffers: training, held-out")
    parser.add_argument("--settings", nargs="+", default=["cold-10", "warm-history-5~0.3"])
    parser.add_argument("--windows", type=int, default=256, help="windows per dataset (at most)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling noise")
    parser.add_argument("--out", type=Path, help="append the rows to this JSON list")
    args = parser.parse_args(argv)
    rows = []
    print(f"{'data':<48} {'episodes':>8} {'setting':<20} {'mse':>7} {'rel':>6} {'repeat':>7}")
    for data in args.data:
        for row in fit_rows(args.run, data, args.settings, args.windows, args.seed):
            rows.append(row)
            print(f"{str(data)[-48:]:<48} {row['episodes']:>8} {row['setting']:<20} "
                  f"{row['mse']:>7.4f} {row['rel']:>6.2f} {row['repeat']:>7.4f}")  # fmt: skip
    if args.out:
        previous = json.loads(args.out.read_text()) if args.out.exists() else []
        args.out.write_text(json.dumps(previous + rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()

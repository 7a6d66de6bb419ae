"""How fast demonstrated actions change: 1 - lag-1 autocorrelation, per dataset.

    python benchmarks/action_roughness.py DATASET.zarr [DATASET.zarr ...]

For each episode and action dimension, the correlation of a_t with a_t+1; roughness is one
minus its mean over dimensions (those that move) and episodes: 0 for actions that drift slowly,
about 1 for white noise. The MPC expert's sampling noise shows here (docs/adroit.md).
"""

from __future__ import annotations

import argparse

import numpy as np

from fastdp.data import ReplayBuffer


def roughness(actions: np.ndarray) -> float:
    """1 - mean lag-1 autocorrelation over the moving dimensions of one episode (T, A)."""
    a = np.asarray(actions, dtype=np.float64)
    if len(a) < 3:
        return float("nan")
    corrs = []
    for dim in a.T:
        x, y = dim[:-1] - dim[:-1].mean(), dim[1:] - dim[1:].mean()
        scale = np.sqrt(np.sum(x**2) * np.sum(y**2))
        if scale > 1e-12:
            corrs.append(np.sum(x * y) / scale)
    return float(1.0 - np.mean(corrs)) if corrs else float("nan")


def dataset_roughness(path) -> tuple[int, float]:
    """(episodes, mean roughness over them) of a zarr dataset."""
    buffer = ReplayBuffer.open(path)
    episodes = np.split(buffer["action"], buffer.episode_ends[:-1])
    values = [roughness(actions) for actions in episodes]
    return buffer.n_episodes, float(np.nanmean(values))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+")
    args = parser.parse_args()
    print("| dataset | episodes | action roughness (1 - lag-1 autocorrelation) |")
    print("|---|---|---|")
    for path in args.datasets:
        episodes, value = dataset_roughness(path)
        print(f"| {path} | {episodes} | {value:.3f} |")


if __name__ == "__main__":
    main()

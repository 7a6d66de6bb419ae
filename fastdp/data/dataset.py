"""`PointCloudDataset`: training windows over a replay buffer as float32 torch tensors.

The arrays are loaded into memory once; samples are gathered through the `SequenceSampler`'s
index tables, so `get_batch(indices)` is one fancy-indexing gather per key (the training hot path).
Items are in environment units; the policy normalizes with `get_normalizer()` (training split only).
"""

from __future__ import annotations

import copy
from pathlib import Path

import fpsample
import numpy as np
import torch

from fastdp.data.normalizer import LimitsNormalizer
from fastdp.data.replay_buffer import ReplayBuffer
from fastdp.data.sampler import SequenceSampler
from fastdp.errors import FastDPError

# zarr key -> dataset/policy key
ZARR_KEYS = {"point_cloud": "point_cloud", "state": "agent_pos", "action": "action"}


def split_episodes(
    n_episodes: int, val_ratio: float, seed: int, max_train_episodes: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, val), both sorted.

    At least one validation episode when `val_ratio > 0`, and always at least one for training.
    """
    if not 0.0 <= val_ratio < 1.0:
        raise FastDPError(f"val_ratio must be in [0, 1), got {val_ratio}")
    rng = np.random.default_rng(seed)
    n_val = 0
    if val_ratio > 0 and n_episodes > 1:
        n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    order = rng.permutation(n_episodes)
    val, train = np.sort(order[:n_val]), np.sort(order[n_val:])
    if max_train_episodes is not None and len(train) > max_train_episodes:
        if max_train_episodes < 1:
            raise FastDPError(f"max_train_episodes must be >= 1, got {max_train_episodes}")
        train = np.sort(rng.choice(train, size=max_train_episodes, replace=False))
    return train, val


def subsample_points(point_cloud: np.ndarray, num_points: int) -> np.ndarray:
    """(T, N, C) -> (T, num_points, C) by farthest point sampling on xyz, deterministically."""
    if point_cloud.shape[1] == num_points:
        return point_cloud
    out = np.empty((len(point_cloud), num_points, point_cloud.shape[2]), point_cloud.dtype)
    for i, frame in enumerate(point_cloud):
        chosen = fpsample.bucket_fps_kdline_sampling(frame[:, :3], num_points, h=5, start_idx=0)
        out[i] = frame[np.sort(chosen.astype(np.int64))]
    return out


class PointCloudDataset(torch.utils.data.Dataset):
    """Every step of every episode in the split is one sample (see docs/data.md for the window)."""

    def __init__(
        self,
        path: str | Path,
        n_obs_steps: int = 2,
        horizon: int = 8,
        val_ratio: float = 0.1,
        seed: int = 0,
        split: str = "train",
        max_train_episodes: int | None = None,
        num_points: int | None = None,
        use_rgb: bool = False,
    ) -> None:
        """Args:
        path: a replay buffer (zarr format 2 or 3, DP3 layout).
        n_obs_steps, horizon: T_o and T_p of the window.
        val_ratio, seed, max_train_episodes: the episode split (`split_episodes`).
        split: "train" or "val".
        num_points: keep this many points per cloud (farthest point sampling); None keeps all.
        use_rgb: keep the rgb channels of (N, 6) clouds; otherwise only xyz is used.
        """
        if split not in ("train", "val"):
            raise FastDPError(f"split must be 'train' or 'val', got {split!r}")
        buffer = ReplayBuffer.open(path)
        buffer.require_keys(list(ZARR_KEYS))
        if buffer.n_episodes == 0:
            raise FastDPError(f"{path} has no complete episodes")
        self.path = Path(path)
        self.attrs = buffer.attrs
        self.episode_ends = buffer.episode_ends
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon

        point_cloud = buffer["point_cloud"]  # (T, N, C)
        if point_cloud.ndim != 3 or point_cloud.shape[2] not in (3, 6):
            raise FastDPError(
                f"{path}: data/point_cloud must be (T, N, 3 or 6), got {point_cloud.shape}"
            )
        if use_rgb and point_cloud.shape[2] != 6:
            raise FastDPError(f"use_rgb needs (T, N, 6) point clouds; {path} stores xyz only")
        if not use_rgb:
            point_cloud = point_cloud[:, :, :3]
        if num_points is not None:
            if num_points > point_cloud.shape[1]:
                raise FastDPError(
                    f"num_points={num_points} but {path} stores {point_cloud.shape[1]} points"
                )
            point_cloud = subsample_points(point_cloud, num_points)
        # Stored as torch tensors so a batch is one index_select per key.
        self._arrays = {
            "point_cloud": torch.from_numpy(np.ascontiguousarray(point_cloud, np.float32)),
            "agent_pos": torch.from_numpy(np.ascontiguousarray(buffer["state"], np.float32)),
            "action": torch.from_numpy(np.ascontiguousarray(buffer["action"], np.float32)),
        }
        for key in ("agent_pos", "action"):
            if self._arrays[key].ndim != 2:
                raise FastDPError(f"{path}: data/{key} must be 2-D (T, D)")

        self.train_episodes, self.val_episodes = split_episodes(
            buffer.n_episodes, val_ratio, seed, max_train_episodes
        )
        self.split = split
        self._set_sampler(self.train_episodes if split == "train" else self.val_episodes)

    def _set_sampler(self, episodes: np.ndarray) -> None:
        self.sampler = SequenceSampler(self.episode_ends, self.n_obs_steps, self.horizon, episodes)
        s = self.sampler
        self._obs_index = torch.from_numpy(s.obs_indices.reshape(-1))  # (S*T_o,)
        self._action_index = torch.from_numpy(s.action_indices.reshape(-1))  # (S*T_p,)
        self._prior_index = torch.from_numpy(s.prior_indices.reshape(-1))  # (S*T_p,)
        self._prior_valid = torch.from_numpy(s.prior_valid.astype(np.float32))  # (S,)

    def get_validation_dataset(self) -> PointCloudDataset:
        """The validation split, sharing this dataset's loaded arrays."""
        val = copy.copy(self)
        val.split = "val"
        val._set_sampler(self.val_episodes)
        return val

    @property
    def n_episodes(self) -> int:
        return len(self.sampler.episodes)

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-step shapes: point_cloud (N, C), agent_pos (D,), action (A,)."""
        return {key: tuple(value.shape[1:]) for key, value in self._arrays.items()}

    def get_normalizer(self) -> LimitsNormalizer:
        """Limits normalizer fitted on every step of the training episodes."""
        train_steps = torch.from_numpy(
            SequenceSampler(self.episode_ends, 1, 1, self.train_episodes).steps
        )
        return LimitsNormalizer.fit(
            {key: value.index_select(0, train_steps) for key, value in self._arrays.items()}
        )

    def __len__(self) -> int:
        return len(self.sampler)

    def get_batch(
        self, indices: np.ndarray | torch.Tensor | list[int], share_frames: bool = False
    ) -> dict:
        """Samples `indices` stacked on a new batch axis, like a collated DataLoader batch.

        share_frames: obs["point_cloud"] holds each distinct frame of the batch once, (U, N, C),
        and obs["frame_index"] (B, T_o) says which frame each window's step is; windows that
        overlap (neighbouring steps, T_o > 1) then share frames, which the encoder runs once.
        """
        idx = torch.as_tensor(np.asarray(indices), dtype=torch.int64).reshape(-1)  # (B,)
        if len(idx) and (int(idx.min()) < -len(self) or int(idx.max()) >= len(self)):
            raise IndexError(f"sample index out of range for a dataset of {len(self)}")
        idx = torch.remainder(idx, max(len(self), 1))
        batch, t_o, t_p = len(idx), self.n_obs_steps, self.horizon
        # Rows of the flattened (S*T, ) index tables for the requested samples. (B*T,)
        obs_rows = (idx[:, None] * t_o + torch.arange(t_o)).reshape(-1)
        act_rows = (idx[:, None] * t_p + torch.arange(t_p)).reshape(-1)
        obs_steps = self._obs_index[obs_rows]
        act_steps = self._action_index[act_rows]
        prior_steps = self._prior_index[act_rows]
        pc, pos, act = (
            self._arrays["point_cloud"],
            self._arrays["agent_pos"],
            self._arrays["action"],
        )
        obs = {"agent_pos": pos.index_select(0, obs_steps).view(batch, t_o, pos.shape[1])}
        if share_frames:
            frames, frame_index = torch.unique(obs_steps, return_inverse=True)
            obs["point_cloud"] = pc.index_select(0, frames)  # (U, N, C)
            obs["frame_index"] = frame_index.view(batch, t_o)
        else:
            obs["point_cloud"] = pc.index_select(0, obs_steps).view(batch, t_o, *pc.shape[1:])
        return {
            "obs": obs,
            "action": act.index_select(0, act_steps).view(batch, t_p, act.shape[1]),
            "prior_action": act.index_select(0, prior_steps).view(batch, t_p, act.shape[1]),
            "prior_valid": self._prior_valid[idx],
        }

    def __getitem__(self, index: int) -> dict:
        batch = self.get_batch([index])
        return {
            "obs": {key: value[0] for key, value in batch["obs"].items()},
            "action": batch["action"][0],
            "prior_action": batch["prior_action"][0],
            "prior_valid": batch["prior_valid"][0],
        }

    def __repr__(self) -> str:
        return (
            f"PointCloudDataset({str(self.path)!r}, split={self.split}, "
            f"episodes={self.n_episodes}, samples={len(self)}, shapes={self.shapes})"
        )

"""Datasets: the zarr replay buffer (DP3 layout), sequence sampler, normalizer, torch Dataset,
and the summary and plots of `fastdp data`.

Imports no other fastdp subpackage (only fastdp.errors); torch only for the Dataset.
"""

from fastdp.data.normalizer import LimitsNormalizer
from fastdp.data.replay_buffer import ReplayBuffer
from fastdp.data.sampler import SequenceSampler

__all__ = ["LimitsNormalizer", "PointCloudDataset", "ReplayBuffer", "SequenceSampler"]


def __getattr__(name: str):
    # The Dataset needs torch (seconds to import); collect workers and `data info` do not.
    if name == "PointCloudDataset":
        from fastdp.data.dataset import PointCloudDataset

        return PointCloudDataset
    raise AttributeError(f"module 'fastdp.data' has no attribute {name!r}")

"""Depth image -> point cloud, with numpy and fpsample only: the one implementation that the
simulation wrapper (`fastdp.envs.pointcloud`) and the robot runtime (`fastdp.deploy.camera`) share,
so that a deployed policy sees the cloud that training saw. Imports no fastdp room (shared).

Intrinsics are given as depth cameras give them (fx, fy, cx, cy in pixels; pixel (u, v) has its
centre at integer u, v, OpenCV's convention); MuJoCo's `fovy` is one case of them
(`Intrinsics.from_fovy`). The camera frame convention of the pose is "opencv" (x right, y down,
looking along +z) or "opengl" (x right, y up, looking along -z: MuJoCo's cameras).
"""

from __future__ import annotations

from dataclasses import dataclass

import fpsample
import numpy as np

SAMPLERS = ("fps", "uniform")
CONVENTIONS = ("opencv", "opengl")


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> Intrinsics:
        """MuJoCo's camera: vertical field of view `fovy`, square pixels, centred axis."""
        focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
        return cls(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


def camera_rays(intrinsics: Intrinsics, convention: str = "opencv") -> np.ndarray:
    """Per-pixel ray directions in the camera frame with unit depth along the optical axis.

    Returns (H * W, 3) float64, row-major over (row, column), row 0 the top of the image.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown camera convention '{convention}'; use one of {CONVENTIONS}")
    k = intrinsics
    cols = (np.arange(k.width) - k.cx) / k.fx  # (W,)
    rows = (np.arange(k.height) - k.cy) / k.fy  # (H,)
    x = np.broadcast_to(cols[None, :], (k.height, k.width))
    y = np.broadcast_to(rows[:, None], (k.height, k.width))
    if convention == "opengl":  # y up, looking along -z
        y, z = -y, np.full((k.height, k.width), -1.0)
    else:
        z = np.ones((k.height, k.width))
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def depth_to_world(
    depth: np.ndarray, rays: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray
) -> np.ndarray:
    """Back-project a depth image (distance along the optical axis) to world xyz.

    depth (H, W) or (H * W,); rays (H * W, 3) from `camera_rays`; cam_pos (3,); cam_mat (3, 3)
    with the camera axes as columns (MuJoCo's `cam_xmat`). Returns (H * W, 3) float32.
    """
    points_cam = rays * depth.reshape(-1, 1)  # (HW, 3) camera frame
    return (points_cam @ cam_mat.T + cam_pos).astype(np.float32)


def crop_mask(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Boolean mask of the points (N, >=3) whose xyz lie inside the box [low, high]."""
    xyz = points[:, :3]
    return np.all((xyz >= low) & (xyz <= high), axis=1)


def sample_indices(
    xyz: np.ndarray, num_points: int, sampler: str, rng: np.random.Generator
) -> np.ndarray:
    """Indices of `num_points` of the points xyz (M, 3), padded by repetition when M is smaller.

    "fps": farthest point sampling (bucket QuickFPS from `fpsample`, started at point 0, so it
    is deterministic); "uniform": a uniform random subset drawn with `rng`.
    """
    total = xyz.shape[0]
    if total <= num_points:
        return np.resize(np.arange(total), num_points)  # repeats 0..M-1 cyclically
    if sampler == "fps":
        # h=5 buckets: the fastest setting measured for the 2k-16k points a 128x128 view gives.
        return fpsample.bucket_fps_kdline_sampling(xyz, num_points, h=5, start_idx=0).astype(
            np.int64
        )
    return np.sort(rng.choice(total, size=num_points, replace=False))


def downsample(
    points: np.ndarray,
    num_points: int,
    crop: tuple[np.ndarray, np.ndarray] | None,
    sampler: str,
    rng: np.random.Generator,
) -> np.ndarray:
    """The observation cloud (num_points, C) float32 from valid points (M, C >= 3): the ones in
    the crop box, sampled; nothing in view gives a constant cloud at the box centre."""
    if crop is not None:
        points = points[crop_mask(points, *crop)]
    if points.shape[0] == 0:
        centre = np.zeros(3, np.float32) if crop is None else (crop[0] + crop[1]) / 2
        points = np.zeros((1, points.shape[1]), np.float32)
        points[0, :3] = centre
    index = sample_indices(points[:, :3], num_points, sampler, rng)
    return np.ascontiguousarray(points[index])

"""`DepthToCloud`: a robot's depth frame + intrinsics + camera pose -> the cropped, sampled point
cloud the exported policy was trained on, with numpy and fpsample only (no torch).

The geometry is `fastdp.geometry`'s, the same code as the simulation wrapper's. The crop box,
point count and sampler come from the export's metadata (`cloud_crop_low`, `cloud_crop_high`,
`cloud_sampler`, `num_points`); an export without them needs them as arguments. The metadata
also names the training camera (`cloud_camera`, `cloud_render_size`) and its pose frame
(`cloud_convention`, "opengl" for MuJoCo): a simulated stand-in passes that convention, a real
camera the one its calibration gives (`convention=`, "opencv" by default).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fastdp import geometry
from fastdp.errors import FastDPError
from fastdp.geometry import Intrinsics


def _vector(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split(",")], dtype=np.float32)


class DepthToCloud:
    """Depth frames -> observation clouds (num_points, 3) float32 in the world (robot) frame.

    Args:
        intrinsics: the depth camera's (fx, fy, cx, cy, size); `Intrinsics.from_fovy` for MuJoCo.
        num_points: points per cloud; crop: (low xyz, high xyz) box or None; sampler: fps|uniform.
        convention: the camera frame of the pose, "opencv" (z forward, y down) or "opengl".
        depth_scale: metres per unit of a uint16 depth image (RealSense: 0.001).
        max_depth: depths at or beyond this (metres) are background; zeros are always missing.
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        num_points: int,
        crop: tuple[Sequence[float], Sequence[float]] | None = None,
        sampler: str = "fps",
        convention: str = "opencv",
        depth_scale: float = 0.001,
        max_depth: float = np.inf,
        seed: int = 0,
    ) -> None:
        if sampler not in geometry.SAMPLERS:
            raise FastDPError(f"unknown sampler '{sampler}'; use one of {geometry.SAMPLERS}")
        if convention not in geometry.CONVENTIONS:
            raise FastDPError(f"unknown convention '{convention}'; use {geometry.CONVENTIONS}")
        self.intrinsics = intrinsics
        self.num_points = int(num_points)
        self.crop = None if crop is None else tuple(np.asarray(b, np.float32) for b in crop)
        self.sampler, self.depth_scale, self.max_depth = sampler, depth_scale, max_depth
        self._rays = geometry.camera_rays(intrinsics, convention)
        self._rng = np.random.default_rng(seed)

    @classmethod
    def from_metadata(
        cls, metadata: Mapping[str, str], intrinsics: Intrinsics, **kwargs
    ) -> DepthToCloud:
        """Configured from an export's metadata (`OnnxPolicy.metadata`); kwargs override it."""
        if metadata.get("point_dim", "3") != "3":
            raise FastDPError(
                f"this policy takes {metadata['point_dim']}-channel points (xyz + rgb); "
                "DepthToCloud makes xyz clouds only"
            )
        if "crop" not in kwargs and "cloud_crop_low" in metadata:
            crop = (_vector(metadata["cloud_crop_low"]), _vector(metadata["cloud_crop_high"]))
            kwargs["crop"] = crop
        if "crop" not in kwargs:
            raise FastDPError(
                "this export has no crop box in its metadata (exported before fastdp wrote it): "
                "pass crop=(low_xyz, high_xyz) as in training, or crop=None"
            )
        kwargs.setdefault("sampler", metadata.get("cloud_sampler", "fps"))
        kwargs.setdefault("num_points", int(metadata["num_points"]))
        return cls(intrinsics, **kwargs)

    def __call__(self, depth: np.ndarray, pose: np.ndarray | tuple) -> np.ndarray:
        """The cloud of one depth frame (H, W) (uint16 in depth units, or float metres) seen
        from `pose`: a 4x4 camera-to-world matrix, or (position (3,), rotation (3, 3))."""
        k = self.intrinsics
        depth = np.asarray(depth)
        if depth.shape != (k.height, k.width):
            raise FastDPError(f"depth must be {k.height}x{k.width}, got {depth.shape}")
        if np.issubdtype(depth.dtype, np.integer):
            depth = depth.astype(np.float64) * self.depth_scale
        position, rotation = _pose(pose)
        depth = depth.reshape(-1)
        xyz = geometry.depth_to_world(depth, self._rays, position, rotation)  # (HW, 3)
        valid = (depth > 0) & np.isfinite(depth) & (depth < self.max_depth)
        points = xyz[valid]
        return geometry.downsample(points, self.num_points, self.crop, self.sampler, self._rng)


def _pose(pose) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(pose, tuple):
        position, rotation = (np.asarray(p, dtype=np.float64) for p in pose)
    else:
        matrix = np.asarray(pose, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise FastDPError(
                f"pose must be a 4x4 matrix or (position, rotation), got {matrix.shape}"
            )
        position, rotation = matrix[:3, 3], matrix[:3, :3]
    if position.shape != (3,) or rotation.shape != (3, 3):
        raise FastDPError("pose must be (position (3,), rotation (3, 3))")
    if not (np.isfinite(position).all() and np.isfinite(rotation).all()):
        raise FastDPError("the camera pose contains NaN or inf")
    return position, rotation

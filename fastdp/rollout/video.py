"""Episode videos: recorded frames with a success border and a step counter, as H.264 MP4."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fastdp.envs.pointcloud import FRAME_SIZE

if TYPE_CHECKING:
    from fastdp.rollout.runner import EpisodeResult

VIDEO_FPS = 20
VIDEO_SIZE = FRAME_SIZE
BORDER = 6


def _annotate(frame: np.ndarray, step: int, success: bool) -> np.ndarray:
    """A green (succeeded by now) or red border and a step counter on one RGB frame."""
    from PIL import Image, ImageDraw

    out = np.array(frame, dtype=np.uint8, copy=True)
    color = (40, 200, 60) if success else (210, 40, 40)
    out[:BORDER], out[-BORDER:], out[:, :BORDER], out[:, -BORDER:] = color, color, color, color
    image = Image.fromarray(out)
    draw = ImageDraw.Draw(image)
    text = f"step {step}" + ("  success" if success else "")
    left, top, right, bottom = draw.textbbox((BORDER + 3, BORDER + 2), text)
    draw.rectangle((BORDER, BORDER, right + 3, bottom + 2), fill=(0, 0, 0))
    draw.text((BORDER + 3, BORDER + 2), text, fill=(255, 255, 255))
    return np.asarray(image)


def write_video(result: EpisodeResult, path: Path, fps: int = VIDEO_FPS) -> Path:
    """Encode an episode's recorded frames as an H.264 MP4 (imageio's ffmpeg)."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
        for step, frame, success in result.frames:
            w.append_data(_annotate(frame, step, success))
    return path

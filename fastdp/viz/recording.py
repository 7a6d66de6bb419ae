"""One Rerun recording: the optional import, its sink (an .rrd file, a spawned viewer or the web
viewer) and the drawing shared by dataset and rollout recordings."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fastdp.errors import FastDPError

VIZ_HINT = "Rerun recordings need the viz extra (rerun-sdk): pip install 'fastdp[viz]'"
APPLICATION_ID = "fastdp"
# Meta-World's SawyerXYZEnv moves the hand's mocap by action[:3] * action_scale, 1/100 by default.
METAWORLD_ACTION_SCALE = 1.0 / 100
EXECUTED_COLOR = (40, 200, 60)
PREDICTED_COLOR = (150, 150, 150)
END_EFFECTOR_COLOR = (230, 60, 200)
FINGER_COLOR = (250, 170, 40)


def import_rerun():
    """The `rerun` module, or FastDPError naming the extra to install."""
    try:
        import rerun
    except ImportError as exc:
        raise FastDPError(VIZ_HINT) from exc
    return rerun


def check_sink(out: Path | None, spawn: bool, web: bool) -> None:
    """FastDPError unless exactly one of --out FILE.rrd, --spawn, --web is asked for."""
    if (out is not None) + bool(spawn) + bool(web) != 1:
        raise FastDPError("give exactly one of --out FILE.rrd, --spawn or --web")
    if out is not None and Path(out).suffix != ".rrd":
        raise FastDPError(f"--out must end in .rrd (a Rerun recording), not {out}")


def open_recording(name: str, out: Path | None = None, spawn: bool = False, web: bool = False):
    """A Rerun RecordingStream that writes to `out`, a spawned viewer or a web viewer (one)."""
    check_sink(out, spawn, web)
    rr = import_rerun()
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.send_recording_name(name)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        rec.save(out)
    elif spawn:
        rec.spawn()  # starts the native viewer (the `rerun` executable shipped with rerun-sdk)
    else:
        rr.serve_web_viewer(connect_to=rec.serve_grpc())
    return rec


def close_recording(rec, web: bool, console=None) -> None:
    """Flush `rec`; for the web viewer, keep serving it until Ctrl-C."""
    rec.flush()
    if not web:
        rec.disconnect()
        return
    if console is not None:
        console.print("serving the web viewer (opened in your browser); Ctrl-C to stop")
    try:
        while True:  # the gRPC server lives in this process
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def height_colors(points: np.ndarray) -> np.ndarray:
    """(N, 3+) points -> (N, 3) uint8: stored rgb (0-255) when there are 6 channels, else turbo by
    height (z), low blue to high red, so the table, objects and arm stand apart."""
    if points.shape[-1] >= 6:
        rgb = points[:, 3:6].astype(np.float64)
        rgb = rgb if rgb.max() > 1.0 else rgb * 255.0
        return np.clip(rgb, 0, 255).astype(np.uint8)
    from matplotlib import colormaps

    z = points[:, 2].astype(np.float64)
    span = float(z.max() - z.min()) if len(z) else 0.0
    unit = (z - z.min()) / span if span > 0 else np.zeros_like(z)
    return (colormaps["turbo"](unit)[:, :3] * 255).astype(np.uint8)


def is_metaworld_state(task: str | None, state_dim: int) -> bool:
    """Meta-World's 9-D agent_pos: end-effector xyz, right pad xyz, left pad xyz (points)."""
    return bool(task) and str(task).startswith("metaworld/") and state_dim == 9


def log_scene(rec, rr, point_cloud: np.ndarray, state: np.ndarray, metaworld: bool) -> None:
    """The cloud under world/, and the robot state: points for Meta-World, else a time series."""
    rec.log(
        "world/point_cloud",
        rr.Points3D(point_cloud[:, :3], colors=height_colors(point_cloud), radii=0.004),
    )
    if metaworld:
        hand = rr.Points3D(state[None, :3], radii=0.012, colors=END_EFFECTOR_COLOR)
        rec.log("world/end_effector", hand)
        fingers = state[3:9].reshape(2, 3)
        rec.log("world/fingers", rr.Points3D(fingers, radii=0.008, colors=FINGER_COLOR))
    elif len(state):
        rec.log("state", rr.Scalars(state.astype(np.float64)))


def log_series_names(rec, rr, entity: str, prefix: str, n: int) -> None:
    """Static names of the channels of a multi-channel Scalars entity (a0, a1, ...)."""
    rec.log(entity, rr.SeriesLines(names=[f"{prefix}{i}" for i in range(n)]), static=True)


def set_step(rec, step: int, episode_step: int) -> None:
    """Both timelines: `step` (the whole recording) and `episode_step` (within the episode)."""
    rec.set_time("step", sequence=int(step))
    rec.set_time("episode_step", sequence=int(episode_step))

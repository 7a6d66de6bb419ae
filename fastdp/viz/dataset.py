"""`fastdp data view`: a replay buffer as a Rerun recording on a step timeline.

Entities: `world/point_cloud` (coloured by height, or rgb when stored), `world/end_effector` and
`world/fingers` (Meta-World's 9-D state; other state as the `state` series), `action` (one
series per channel), `camera/image` (when stored), `episode` (a log line at each episode start)
and the static `provenance` document. Timelines: `step` (the buffer's step index) and
`episode_step`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fastdp.data.replay_buffer import ReplayBuffer
from fastdp.errors import FastDPError
from fastdp.viz.recording import (
    import_rerun,
    is_metaworld_state,
    log_scene,
    log_series_names,
    set_step,
)

PROVENANCE_KEYS = ("task", "env_id", "camera", "expert", "num_points", "seed", "sampler")
DEFAULT_EPISODES = 3


def pick_episodes(n_episodes: int, episodes: Sequence[int] | None) -> list[int]:
    """The episode indices to record (negative from the end); default the first few."""
    if n_episodes == 0:
        raise FastDPError("the dataset has no complete episodes to view")
    if not episodes:
        return list(range(min(DEFAULT_EPISODES, n_episodes)))
    picked = []
    for index in episodes:
        if not -n_episodes <= index < n_episodes:
            raise FastDPError(f"episode {index} out of range: the dataset has {n_episodes}")
        picked.append(index % n_episodes)
    return list(dict.fromkeys(picked))  # in the order given, once each


def provenance_text(attrs: dict, path: Path) -> str:
    """A markdown table of where the data came from (task, camera, expert, ...)."""
    lines = [f"# {path.name}", "", "| attribute | value |", "|---|---|"]
    for key in PROVENANCE_KEYS:
        if key in attrs:
            lines.append(f"| {key} | {json.dumps(attrs[key])} |")
    return "\n".join(lines) + "\n"


def record_dataset(rec, buffer: ReplayBuffer, episodes: Sequence[int] | None = None) -> dict:
    """Log the chosen episodes of `buffer` into `rec`; {"episodes": [...], "steps": n logged}."""
    rr = import_rerun()
    buffer.require_keys(["point_cloud", "action"])
    attrs, picked = buffer.attrs, pick_episodes(buffer.n_episodes, episodes)
    ends = buffer.episode_ends
    document = rr.TextDocument(provenance_text(attrs, buffer.path), media_type="text/markdown")
    rec.log("provenance", document, static=True)
    logged = 0
    for index in picked:
        episode = buffer.get_episode(index)
        start = int(ends[index - 1]) if index > 0 else 0
        state = episode.get("state", np.zeros((len(episode["action"]), 0), np.float32))
        metaworld = is_metaworld_state(attrs.get("task"), state.shape[-1])
        if logged == 0:
            log_series_names(rec, rr, "action", "a", episode["action"].shape[-1])
            if state.shape[-1] and not metaworld:
                log_series_names(rec, rr, "state", "s", state.shape[-1])
        for t in range(len(episode["action"])):
            set_step(rec, start + t, t)
            if t == 0:
                rec.log("episode", rr.TextLog(f"episode {index}: {len(episode['action'])} steps"))
            log_scene(rec, rr, episode["point_cloud"][t], state[t], metaworld)
            rec.log("action", rr.Scalars(episode["action"][t].astype(np.float64)))
            if "img" in episode:
                rec.log("camera/image", rr.Image(_hwc(episode["img"][t])))
        logged += len(episode["action"])
    return {"episodes": picked, "steps": logged}


def _hwc(image: np.ndarray) -> np.ndarray:
    """(3, H, W) -> (H, W, 3); (H, W, 3) as it is."""
    if image.ndim == 3 and image.shape[0] in (3, 4) and image.shape[-1] not in (3, 4):
        return np.moveaxis(image, 0, -1)
    return image

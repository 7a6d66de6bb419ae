"""`fastdp eval --rerun FILE.rrd`: closed-loop rollouts as a Rerun recording.

`RolloutRecorder` is the runner's `on_chunk` callback: it keeps the chunks of the chosen episodes
and, in `write()`, logs them one episode after another on the `step` timeline (`episode_step`
restarts at 0), so the recording does not depend on how many workers played them.

Entities: `world/point_cloud`, `world/end_effector`, `world/fingers` (what the policy saw at each
chunk start); `world/chunk/predicted` and `world/chunk/executed` (Meta-World: the end-effector
path the chunk implies, cumulative xyz deltas times the env's action scale); `chunk/predicted`
and `chunk/executed` (every task: the action channels over the chunk's steps); `action` (the
executed actions, per env step); `policy/latency_ms`, `policy/warm`, `policy/denoising_steps`;
`episode/success`; `episode` (log lines: start, success or failure).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fastdp.rollout.runner import ChunkEvent
from fastdp.viz.recording import (
    EXECUTED_COLOR,
    METAWORLD_ACTION_SCALE,
    PREDICTED_COLOR,
    import_rerun,
    is_metaworld_state,
    log_scene,
    log_series_names,
    set_step,
)


def end_effector_path(position: np.ndarray, chunk: np.ndarray, scale: float) -> np.ndarray:
    """(T_p + 1, 3): the hand's path implied by a Meta-World chunk, from `position` (3,) on."""
    deltas = chunk[:, :3].astype(np.float64) * scale  # (T_p, 3)
    return np.concatenate([position[None, :3], position[None, :3] + np.cumsum(deltas, axis=0)])


class RolloutRecorder:
    """Collects the `ChunkEvent`s of `episodes` (indices) for a recording of task `task_id`."""

    def __init__(self, task_id: str, episodes: Sequence[int], policy=None, seed: int = 0):
        self.task_id, self.seed = task_id, seed
        self.episodes = sorted(set(int(e) for e in episodes))
        self.num_steps = getattr(policy, "num_steps", None)  # denoising steps, cold start
        self.warmup_steps = getattr(policy, "warmup_steps", None)  # and warm
        self.events: dict[int, list[ChunkEvent]] = {e: [] for e in self.episodes}

    def __call__(self, event: ChunkEvent) -> None:
        if event.episode in self.events:
            self.events[event.episode].append(event)

    def write(self, rec) -> dict:
        """Log every kept episode into `rec`, in episode order; {"episodes", "chunks", "steps"}."""
        rr = import_rerun()
        offset, n_chunks = 0, 0
        for index in self.episodes:
            events = self.events[index]
            if not events:
                continue
            if offset == 0:
                log_series_names(rec, rr, "action", "a", events[0].chunk.shape[-1])
            set_step(rec, offset, 0)
            rec.log("episode", rr.TextLog(f"episode {index} (env seed {self.seed + index})"))
            for event in events:
                self._log_chunk(rec, rr, offset, event)
            last = events[-1]
            offset += last.step + last.n_executed + 1  # one empty step between episodes
            n_chunks += len(events)
        kept = [e for e in self.episodes if self.events[e]]
        return {"episodes": kept, "chunks": n_chunks, "steps": offset}

    def _log_chunk(self, rec, rr, offset: int, event: ChunkEvent) -> None:
        set_step(rec, offset + event.step, event.step)
        cloud, state = event.obs["point_cloud"][-1], event.obs["agent_pos"][-1]  # newest frame
        metaworld = is_metaworld_state(self.task_id, state.shape[-1])
        log_scene(rec, rr, cloud, state, metaworld)
        n = event.n_executed
        if metaworld:
            path = end_effector_path(state, event.chunk, METAWORLD_ACTION_SCALE)
            predicted = rr.LineStrips3D([path], colors=PREDICTED_COLOR, radii=0.002)
            rec.log("world/chunk/predicted", predicted)
            executed = rr.LineStrips3D([path[: n + 1]], colors=EXECUTED_COLOR, radii=0.004)
            rec.log("world/chunk/executed", executed)
        steps = np.arange(len(event.chunk), dtype=np.float64)
        strips = [np.stack([steps, event.chunk[:, a]], axis=1) for a in range(event.chunk.shape[1])]
        rec.log("chunk/predicted", rr.LineStrips2D(strips, colors=PREDICTED_COLOR))
        rec.log("chunk/executed", rr.LineStrips2D([s[:n] for s in strips], colors=EXECUTED_COLOR))
        denoising = self.warmup_steps if event.warm else self.num_steps
        rec.log("policy/latency_ms", rr.Scalars([event.ms]))
        rec.log("policy/warm", rr.Scalars([float(event.warm)]))
        if denoising is not None:
            rec.log("policy/denoising_steps", rr.Scalars([float(denoising)]))
        for k in range(n):  # the executed actions, one env step each
            set_step(rec, offset + event.step + k, event.step + k)
            rec.log("action", rr.Scalars(event.chunk[k].astype(np.float64)))
        rec.log("episode/success", rr.Scalars([float(event.success)]))  # by the chunk's end
        if event.done:
            set_step(rec, offset + event.step + n, event.step + n)
            rec.log("episode", _end_line(rr, event))


def _end_line(rr, event: ChunkEvent):
    """The episode's last log line: success (info), failure (warn) or an env error."""
    steps = event.step + event.n_executed
    if event.error is not None:
        return rr.TextLog(f"episode {event.episode}: env error: {event.error}", level="ERROR")
    if event.success:
        return rr.TextLog(f"episode {event.episode}: success ({steps} steps)", level="INFO")
    return rr.TextLog(f"episode {event.episode}: failed after {steps} steps", level="WARN")

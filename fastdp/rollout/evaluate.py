"""`evaluate()`: closed-loop success (95% Wilson interval), returns, policy latency and videos."""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np

from fastdp.errors import FastDPError
from fastdp.rollout.runner import (
    ChunkEnvFactory,
    ChunkEvent,
    EpisodeResult,
    PolicyCall,
    run_episodes,
)
from fastdp.rollout.stats import (
    action_smoothness,
    latency_stats,
    reward_progress,
    wilson_interval,
)
from fastdp.rollout.video import VIDEO_SIZE, write_video

__all__ = ["check_env_fits", "check_policy_fits", "evaluate", "latency_stats", "wilson_interval"]


def summarize(
    task_id: str, results: list[EpisodeResult], calls: list[PolicyCall], workers: int
) -> dict:
    """The results dict of `evaluate()` from the runner's episode results and timed calls."""
    n = len(results)
    n_success = sum(r.success for r in results)
    lo, hi = wilson_interval(n_success, n)
    steps = [r.steps_to_success for r in results if r.success]
    smooth = [action_smoothness(r.actions, r.chunk_starts) for r in results]
    return {
        "task": task_id,
        "episodes": n,
        "n_success": n_success,
        "success_rate": n_success / n if n else 0.0,
        "ci95": [lo, hi],
        "mean_steps_to_success": float(np.mean(steps)) if steps else None,
        "mean_return": float(np.mean([r.episode_return for r in results])) if n else None,
        "n_errors": sum(r.error is not None for r in results),
        "latency_ms": latency_stats(calls, workers),
        "smoothness": {
            key: _mean_defined([s[key] for s in smooth])
            for key in ("step_change", "boundary_jump", "jerk")
        },
        "per_episode": [
            {
                "seed": r.seed,
                "success": r.success,
                "steps_to_success": r.steps_to_success,
                "return": r.episode_return,
                "steps": r.steps,
                "error": r.error,
                "initial_obs_digest": r.initial_obs_digest,
                **s,
                **reward_progress(r.rewards),
            }
            for r, s in zip(results, smooth, strict=True)
        ],
        "videos": [],
    }


def _mean_defined(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _policy_description(policy) -> dict:
    names = ["n_obs_steps", "horizon", "n_action_steps", "warmup", "warmup_prior", "warmup_steps"]
    names += ["num_steps", "warmup_start", "warmup_std", "warmup_start_timestep"]
    kinds = int | float | str
    return {k: getattr(policy, k) for k in names if isinstance(getattr(policy, k, None), kinds)}


def describe_inference(policy: dict) -> str:
    """One line saying how chunks were denoised, from results.json's "policy" entry."""
    cold = f"{policy.get('num_steps', '?')} DDIM steps from noise"
    if not policy.get("warmup"):
        return f"cold: {cold}"
    k, std = policy.get("warmup_start_timestep"), policy.get("warmup_std")
    where = f"k={k}" if k is not None else policy.get("warmup_start", "?")
    noise = f", noise std {std:.2f}" if isinstance(std, float) else ""
    return (
        f"warm: {policy.get('warmup_prior', '?')} prior, {policy.get('warmup_steps', '?')} DDIM "
        f"steps from {where} (start {policy.get('warmup_start', '?')}{noise}); first chunk {cold}"
    )


def evaluate(
    policy,
    task_id: str,
    episodes: int = 20,
    seed: int = 0,
    workers: int = 1,
    videos: int = 0,
    out_dir: str | Path | None = None,
    env_kwargs: dict | None = None,
    max_episode_steps: int | None = None,
    progress: bool = True,
    *,
    wrappers: Sequence[Callable[[gym.Env], gym.Env]] = (),
    make_base: Callable[[], gym.Env] | None = None,
    on_chunk: Callable[[ChunkEvent], None] | None = None,
) -> dict:
    """Run `episodes` closed-loop episodes of `policy` on `task_id`; see docs/evaluation.md.

    policy: the runner callable (TorchChunkPolicy or OnnxPolicy). Episode j uses env seed seed + j
    and noise from its own generator, so results do not depend on `workers`. With `out_dir`,
    writes results.json there and the first `videos` episodes as MP4s under out_dir/videos/.
    wrappers: applied to each base env (fault injection); make_base: replaces `make_env` (tests).
    on_chunk: called with each `ChunkEvent` (what a Rerun recording of the rollouts draws).
    """
    from fastdp.envs import get_task, make_env

    for name, value, low in (
        ("episodes", episodes, 1),
        ("workers", workers, 1),
        ("seed", seed, 0),
        ("videos", videos, 0),
        ("max_episode_steps", max_episode_steps, 1),
    ):
        if value is not None and value < low:
            raise FastDPError(f"{name} must be at least {low}, got {value}")
    if videos and out_dir is None:
        raise FastDPError("videos need an output directory (out_dir)")
    spec = get_task(task_id)  # FastDPError for an unknown task
    check_policy_fits(policy, spec)
    steps = int(spec.max_episode_steps if max_episode_steps is None else max_episode_steps)
    if make_base is None:
        make_base = functools.partial(
            make_env, task_id, max_episode_steps=steps, **(env_kwargs or {})
        )
    n_videos = min(videos, episodes)
    factory = ChunkEnvFactory(
        make_base=make_base,
        n_obs_steps=int(policy.n_obs_steps),
        n_action_steps=int(policy.n_action_steps),
        max_episode_steps=steps,
        video_seeds=[seed + j for j in range(n_videos)],
        frame_size=VIDEO_SIZE,
        wrappers=tuple(wrappers),
    )
    out = Path(out_dir) if out_dir is not None else None
    video_paths: list[str] = []

    def write_episode_video(result: EpisodeResult) -> None:
        if result.frames and out is not None:
            tag = "success" if result.success else "fail"
            path = out / "videos" / f"episode_{result.index:03d}_seed{result.seed}_{tag}.mp4"
            video_paths.append(str(write_video(result, path)))
            result.frames.clear()

    start = time.perf_counter()
    with _progress_bar(progress, episodes, task_id) as advance:

        def on_episode_end(result: EpisodeResult) -> None:
            write_episode_video(result)
            advance(result)

        results, calls = run_episodes(
            policy, factory, episodes, seed=seed, workers=workers,
            on_episode_end=on_episode_end, on_chunk=on_chunk,
        )  # fmt: skip
    summary = summarize(task_id, results, calls, workers)
    summary["videos"] = sorted(video_paths)
    summary.update(
        seed=seed,
        workers=min(workers, episodes),
        max_episode_steps=steps,
        policy=_policy_description(policy),
        wall_s=time.perf_counter() - start,
    )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def check_env_fits(shapes: dict, task_id: str) -> dict:
    """Build the task's env as the policy saw it and compare spaces; returns make_env kwargs.

    shapes: a policy config dict or ONNX metadata (keys action_dim, agent_pos_dim, num_points,
    point_dim / use_rgb where known). One clear FastDPError line on a mismatch.
    """
    from fastdp.envs import get_task, make_env

    spec = get_task(task_id)
    env_kwargs = {}
    if shapes.get("num_points"):
        env_kwargs["num_points"] = int(shapes["num_points"])
    use_rgb = str(shapes.get("use_rgb")).lower() == "true" or int(shapes.get("point_dim") or 3) == 6
    env_kwargs["use_rgb"] = use_rgb
    env = make_env(task_id, **env_kwargs)
    try:
        obs_space, action_space = env.observation_space, env.action_space
    finally:
        env.close()
    found = {
        "action_dim": int(action_space.shape[-1]),
        "agent_pos_dim": int(obs_space["agent_pos"].shape[-1]),
        "num_points": int(obs_space["point_cloud"].shape[0]),
        "point_dim": int(obs_space["point_cloud"].shape[-1]),
    }
    for name, value in found.items():
        expected = shapes.get(name)
        if expected is not None and int(expected) != value:
            raise FastDPError(
                f"the policy expects {name}={int(expected)} but {spec.id} gives {value}: "
                "it was trained for another task or observation setting"
            )
    return env_kwargs


def check_policy_fits(policy, spec) -> None:
    """FastDPError when the policy's action (or agent_pos) size does not fit the task."""
    for name, env_value in (("action_dim", spec.action_dim), ("agent_pos_dim", spec.agent_pos_dim)):
        value = getattr(policy, name, None)
        if isinstance(value, int) and value != env_value:
            raise FastDPError(
                f"the policy's {name} is {value} but {spec.id} has {env_value}: "
                "it was trained on another task"
            )


class _progress_bar:
    """Context manager yielding `advance(result)`; a rich bar over episodes (or nothing)."""

    def __init__(self, enabled: bool, total: int, task_id: str):
        from fastdp.progress import ProgressBar, bar_column, count_column, elapsed_column

        self.task_id, self.n_success, self.done = task_id, 0, 0
        self._bar = ProgressBar(
            "[progress.description]{task.description}",
            bar_column(),
            count_column(),
            elapsed_column(),
            description=f"eval {task_id}",
            total=total,
            enabled=enabled,
        )

    def __enter__(self):
        self._bar.start()
        return self.advance

    def advance(self, result: EpisodeResult) -> None:
        self.n_success += result.success
        self.done += 1
        description = f"eval {self.task_id}: {self.n_success}/{self.done} succeeded"
        self._bar.update(advance=1, description=description)

    def __exit__(self, *exc):
        self._bar.stop()
        return False

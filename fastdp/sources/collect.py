"""Record scripted-expert episodes with point-cloud observations into a replay buffer.

Attempt `a` (0, 1, 2, ...) resets the env with a seed derived from (seed, a) only, and attempts
are committed in index order, so the dataset is bit-identical whatever the number of workers and
however often the run was interrupted and resumed. Each episode is appended atomically by the
replay buffer; after it, the provenance attributes record its seed and the next attempt index.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fastdp.envs.noise import ActionNoise, check_std, derived_seed
from fastdp.envs.pointcloud import NUM_POINTS, RENDER_SIZE
from fastdp.errors import FastDPError

# Attributes that must match for --resume to continue a dataset.
_RESUME_KEYS = (
    "task",
    "camera",
    "num_points",
    "seed",
    "image",
    "max_episode_steps",
    "keep_failures",
    "expert_config",
    "action_noise",
)


@dataclass(frozen=True)
class CollectConfig:
    """What `fastdp collect` records; every field is a CLI flag of the same name."""

    task: str
    episodes: int
    out: Path
    num_points: int = NUM_POINTS
    seed: int = 0
    camera: str | None = None
    image: bool = False
    keep_failures: bool = False
    overwrite: bool = False
    resume: bool = False
    workers: int = 1
    max_attempts: int | None = None  # default: 3 * episodes
    max_episode_steps: int | None = None  # default: the task's episode length
    expert_config: dict[str, object] | None = None  # planner settings (Adroit's MPC expert)
    action_noise: float = 0.0  # std of the executed actions' noise (fastdp.envs.noise: DART)


@dataclass
class CollectProgress:
    """Counters passed to the progress callback after every finished attempt."""

    kept: int
    failed: int
    target: int
    steps: int
    elapsed_s: float
    resumed_from: int = 0
    attempts: int = 0

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def success_rate(self) -> float:
        """The share of finished attempts in which the expert succeeded (0 before the first)."""
        return (self.attempts - self.failed) / self.attempts if self.attempts else 0.0


@dataclass
class CollectResult:
    path: Path
    kept: int
    failed: int
    attempts: int
    steps: int
    elapsed_s: float
    episode_seeds: list[int] = field(default_factory=list)


class AttemptsExhausted(FastDPError):
    """The attempt bound was reached before enough episodes succeeded (the kept ones are saved)."""


class ResumeMismatch(FastDPError):
    """A dataset to resume was collected with other settings (task, camera, expert, ...)."""


def attempt_seed(seed: int, attempt: int) -> int:
    """The env seed of attempt `attempt`: a function of (seed, attempt) only."""
    return derived_seed(seed, attempt)


def run_expert_episode(env, expert, seed: int, image: bool) -> tuple[dict[str, np.ndarray], bool]:
    """Run the expert for the env's full episode length (as DP3 does, success or not).

    Returns the episode arrays (T leading) and whether any step succeeded.
    """
    obs, info = env.reset(seed=seed)
    if hasattr(expert, "reset"):  # a planning expert draws its noise from the episode's seed
        expert.reset(seed)
    steps: dict[str, list] = {"point_cloud": [], "state": [], "action": [], "full_state": []}
    if image:
        steps["img"] = []
    success = False
    while True:
        action = expert.act(info["full_state"])
        steps["point_cloud"].append(obs["point_cloud"])
        steps["state"].append(obs["agent_pos"])
        steps["full_state"].append(np.asarray(info["full_state"], dtype=np.float32))
        steps["action"].append(action)
        if image:
            steps["img"].append(obs["image"])
        obs, _reward, terminated, truncated, info = env.step(action)
        success = success or bool(info["success"])
        if terminated or truncated:
            break
    return {key: np.stack(values) for key, values in steps.items()}, success


# -- worker side -----------------------------------------------------------------------------
_WORKER: dict = {}


def _make_worker(config: CollectConfig) -> tuple:
    from fastdp.envs.make import make_env, make_expert

    env = make_env(
        config.task,
        num_points=config.num_points,
        camera=config.camera,
        image=config.image,
        max_episode_steps=config.max_episode_steps,
    )
    if config.action_noise > 0:
        env = ActionNoise(env, config.action_noise)
    return env, make_expert(config.task, config.expert_config)


def _exit_with_parent() -> None:
    """Exit when the parent process dies: a killed `fastdp collect` (kill -9, OOM) never closes
    the pool's queues, so its workers would otherwise wait on them forever."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent's sentinel closes
        os._exit(1)

    threading.Thread(target=watch, name="fastdp-parent-watch", daemon=True).start()


def _init_worker(config: CollectConfig) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    _exit_with_parent()
    _WORKER["env"], _WORKER["expert"] = _make_worker(config)
    _WORKER["config"] = config


def _worker_attempt(attempt: int) -> tuple[int, dict[str, np.ndarray], bool]:
    config = _WORKER["config"]
    episode, success = run_expert_episode(
        _WORKER["env"], _WORKER["expert"], attempt_seed(config.seed, attempt), config.image
    )
    return attempt, episode, success


# -- parent side -----------------------------------------------------------------------------
def _close(env, expert) -> None:
    env.close()
    if hasattr(expert, "close"):
        expert.close()


def _provenance(config: CollectConfig, spec, camera: str, steps: int) -> dict:
    from fastdp.envs import metaworld as mw
    from fastdp.envs.make import cloud_settings, expert_settings

    attrs = {
        "task": spec.id,
        "env_id": spec.env_id,
        "camera": camera,
        "num_points": config.num_points,
        "seed": config.seed,
        "expert": spec.expert,
        "expert_config": expert_settings(spec.id, config.expert_config),
        "image": config.image,
        "keep_failures": config.keep_failures,
        "action_noise": config.action_noise,
        "max_episode_steps": steps,
        "sampler": "fps",
        "render_size": RENDER_SIZE,
        "agent_pos": "end-effector xyz, right pad xyz, left pad xyz",
        "episode_seeds": [],
        "episode_attempts": [],
        "episode_success": [],
        "next_attempt": 0,
    }
    if spec.suite == "metaworld":
        attrs.update(camera_pos=list(mw.CAMERA_POS), crop=[list(mw.CROP_LOW), list(mw.CROP_HIGH)])
    else:
        cloud = cloud_settings(spec.id, camera)
        attrs.update(
            agent_pos="24 hand joint angles (DP3's Adroit state)",
            crop=[cloud["crop_low"].tolist(), cloud["crop_high"].tolist()],
        )
    return attrs


def _open_for_resume(config: CollectConfig, expected: dict):
    from fastdp.data import ReplayBuffer

    buffer = ReplayBuffer.open(config.out, mode="a")
    attrs = buffer.attrs
    for key in _RESUME_KEYS:
        recorded = attrs.get(key, 0.0 if key == "action_noise" else None)  # older: no noise
        if key == "expert_config" and isinstance(recorded, dict):
            from fastdp.envs.mpc import recorded_settings

            recorded = recorded_settings(recorded)
        if recorded != expected[key]:
            raise ResumeMismatch(
                f"cannot resume {config.out}: it was collected with {key}={recorded!r}, "
                f"this run asks for {key}={expected[key]!r}"
            )
    seeds = list(attrs.get("episode_seeds", []))
    attempts = list(attrs.get("episode_attempts", []))
    success = list(attrs.get("episode_success", []))
    next_attempt = int(attrs.get("next_attempt", 0))
    if attempts:
        # Attempts are committed in order. (A kill inside an older fastdp's attribute update,
        # which wrote one key at a time, could leave next_attempt behind the list.)
        next_attempt = max(next_attempt, attempts[-1] + 1)
    n = buffer.n_episodes
    if len(attempts) == n - 1:
        # Killed after the episode was committed but before its attributes: it was the attempt
        # the attributes name next (attempts are committed in order).
        attempts.append(next_attempt)
        seeds.append(attempt_seed(config.seed, next_attempt))
        success.append(True if not config.keep_failures else None)
        next_attempt += 1
    elif len(attempts) != n:
        raise FastDPError(
            f"cannot resume {config.out}: it holds {n} episodes but its attributes describe "
            f"{len(attempts)}; collect into a new path"
        )
    buffer.update_attrs(
        {
            "episode_seeds": seeds,
            "episode_attempts": attempts,
            "episode_success": success,
            "next_attempt": next_attempt,
        }
    )
    return buffer


def collect(
    config: CollectConfig, on_progress: Callable[[CollectProgress], None] | None = None
) -> CollectResult:
    """Collect `config.episodes` expert episodes into the replay buffer at `config.out`.

    Raises FastDPError for user mistakes (unknown task, existing output, bad numbers) and when
    the attempt bound is reached before enough episodes succeeded (the kept ones stay saved).
    """
    from fastdp.envs.registry import get_task

    spec = get_task(config.task)
    max_attempts = _check_config(config, spec)
    steps_per_episode = config.max_episode_steps or spec.max_episode_steps
    camera = config.camera or spec.default_camera
    config = CollectConfig(**{**asdict(config), "task": spec.id, "out": Path(config.out)})
    buffer = _open_buffer(config, _provenance(config, spec, camera, steps_per_episode))
    ledger = _Ledger(buffer, config, on_progress)
    ledger.report()
    if ledger.kept < config.episodes:
        run = _run_serial if config.workers == 1 else _run_parallel
        run(config, ledger.next_attempt, max_attempts, lambda: ledger.kept, ledger.commit)
    result = CollectResult(
        config.out,
        ledger.kept,
        ledger.failed,
        ledger.next_attempt,
        ledger.steps,
        ledger.elapsed_s(),
        ledger.seeds,
    )
    if ledger.kept < config.episodes:
        raise AttemptsExhausted(
            f"only {ledger.kept} of {config.episodes} episodes succeeded within {max_attempts} "
            f"attempts; {config.out} holds the {ledger.kept} kept episodes (pass --resume with a "
            "larger --max-attempts)"
        )
    return result


def _check_config(config: CollectConfig, spec) -> int:
    """FastDPError for numbers and flags that cannot work; returns the attempt bound."""
    if spec.expert is None:
        raise FastDPError(f"task '{spec.id}' has no scripted expert to collect with")
    if config.episodes < 1:
        raise FastDPError(f"--episodes must be at least 1, got {config.episodes}")
    if config.workers < 1:
        raise FastDPError(f"--workers must be at least 1, got {config.workers}")
    if config.num_points < 1:
        raise FastDPError(f"--num-points must be at least 1, got {config.num_points}")
    check_std(config.action_noise, "--action-noise")
    if config.resume and config.overwrite:
        raise FastDPError("--resume and --overwrite contradict each other; pass one")
    max_attempts = config.max_attempts if config.max_attempts is not None else 3 * config.episodes
    if max_attempts < config.episodes:
        raise FastDPError(
            f"--max-attempts ({max_attempts}) is below --episodes ({config.episodes})"
        )
    return max_attempts


def _open_buffer(config: CollectConfig, attrs: dict):
    """The replay buffer to append to: resumed, or new (after one env was built successfully)."""
    from fastdp.data import ReplayBuffer

    out = config.out
    if config.resume and out.exists():
        return _open_for_resume(config, attrs)
    if out.exists() and not config.overwrite:
        raise FastDPError(
            f"{out} already exists; pass --resume to continue it or --overwrite to replace it"
        )
    # Build one env first so that a bad camera or missing GL fails before anything is written.
    env, expert = _make_worker(config)
    _close(env, expert)
    return ReplayBuffer.create(out, attrs=attrs, overwrite=config.overwrite)


class _Ledger:
    """The counters and provenance lists of a collection, committed episode by episode."""

    def __init__(self, buffer, config: CollectConfig, on_progress):
        self.buffer, self.config, self.on_progress = buffer, config, on_progress
        attrs = buffer.attrs
        self.seeds, self.attempts = list(attrs["episode_seeds"]), list(attrs["episode_attempts"])
        self.success_flags = list(attrs["episode_success"])
        self.next_attempt = int(attrs["next_attempt"])
        self.resumed_from = buffer.n_episodes
        # failed = attempts whose expert did not succeed, whether or not they were kept
        self.kept, self.steps = buffer.n_episodes, 0
        self.failed = (
            self.next_attempt - self.kept + sum(flag is False for flag in self.success_flags)
        )
        self.start = time.perf_counter()

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.start

    def report(self) -> None:
        if self.on_progress is not None:
            self.on_progress(
                CollectProgress(
                    self.kept,
                    self.failed,
                    self.config.episodes,
                    self.steps,
                    self.elapsed_s(),
                    self.resumed_from,
                    self.next_attempt,
                )
            )

    def commit(self, attempt: int, episode: dict[str, np.ndarray], success: bool) -> None:
        """Book one finished attempt (appending its episode when kept) and report progress."""
        self.steps += len(episode["action"])
        self.next_attempt = attempt + 1
        if success or self.config.keep_failures:
            self.buffer.append_episode(episode)
            self.seeds.append(attempt_seed(self.config.seed, attempt))
            self.attempts.append(attempt)
            self.success_flags.append(bool(success))
            self.kept += 1
        self.failed += not success
        self.buffer.update_attrs(
            {
                "episode_seeds": self.seeds,
                "episode_attempts": self.attempts,
                "episode_success": self.success_flags,
                "next_attempt": self.next_attempt,
            }
        )
        self.report()


def _run_serial(config, first_attempt, max_attempts, kept, commit) -> None:
    env, expert = _make_worker(config)
    try:
        attempt = first_attempt
        while kept() < config.episodes and attempt < max_attempts:
            episode, success = run_expert_episode(
                env, expert, attempt_seed(config.seed, attempt), config.image
            )
            commit(attempt, episode, success)
            attempt += 1
    finally:
        _close(env, expert)


def _run_parallel(config, first_attempt, max_attempts, kept, commit) -> None:
    """Run attempts in worker processes; commit them strictly in attempt order."""
    context = multiprocessing.get_context("spawn")  # no GL/fork surprises in the children
    pool = cf.ProcessPoolExecutor(
        config.workers, mp_context=context, initializer=_init_worker, initargs=(config,)
    )
    pending: dict[int, cf.Future] = {}
    finished: dict[int, tuple] = {}
    next_submit, next_commit = first_attempt, first_attempt
    try:
        while kept() < config.episodes and next_commit < max_attempts:
            # Keep every worker busy, but never run past what could still be needed.
            needed = config.episodes - kept()
            while (
                len(pending) + len(finished) < min(2 * config.workers, needed + config.workers)
                and next_submit < max_attempts
            ):
                pending[next_submit] = pool.submit(_worker_attempt, next_submit)
                next_submit += 1
            if next_commit in pending:
                done, _ = cf.wait(pending.values(), return_when=cf.FIRST_COMPLETED)
                for future in done:
                    attempt, episode, success = future.result()
                    del pending[attempt]
                    finished[attempt] = (episode, success)
            while next_commit in finished and kept() < config.episodes:
                commit(next_commit, *finished.pop(next_commit))
                next_commit += 1
    finally:
        pool.shutdown(wait=False, cancel_futures=True)

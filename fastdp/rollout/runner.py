"""Closed-loop runner: drive a chunk policy through a batch of action-chunk envs.

Each worker env is `EpisodeGuard(ActionChunkWrapper(StepRecorder(base_env)))`:

- `StepRecorder` (below the chunk wrapper) logs every env step: the action executed, the reward,
  `info["success"]` and, for video episodes, an RGB frame;
- `ActionChunkWrapper` stacks the last `T_o` observations and executes `T_a` actions per step;
- `EpisodeGuard` (outermost) turns an exception in `reset`/`step` into a finished episode with
  `info["error"]`, ignores steps after the episode ended (vector envs step every row together) and
  hands the step log back in `info["step_log"]`.

The runner keeps one `EpisodeState` per row: which episode it plays, its noise generator, the
actions executed so far and the last predicted chunk, from which it builds the warm-start prior.
Episode `j` uses env seed `seed + j` and noise from `np.random.default_rng([seed, j])`, so the
results are the same for any number of workers.
"""

from __future__ import annotations

import hashlib
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from fastdp.deploy.prior import warm_start_prior
from fastdp.envs.chunk import ActionChunkWrapper
from fastdp.envs.pointcloud import FRAME_SIZE


# --------------------------------------------------------------------------- worker-side wrappers
@dataclass
class StepLog:
    """What happened in the env steps since the last `pop()` (one chunk, or a reset)."""

    actions: list[np.ndarray] = field(default_factory=list)  # each (A,)
    rewards: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # each (H, W, 3) uint8
    frame_steps: list[int] = field(default_factory=list)  # env step index of each frame
    initial_obs_digest: str | None = None  # sha1 of the first observation after a reset


class StepRecorder(gym.Wrapper):
    """Logs each env step (action, reward, success) and, when asked, an RGB frame per step."""

    def __init__(self, env: gym.Env, frame_size: int = FRAME_SIZE):
        super().__init__(env)
        self.frame_size = frame_size
        self.record_frames = False
        self.steps = 0
        self._log = StepLog()

    def _frame(self) -> None:
        render_rgb = self.env.get_wrapper_attr("render_rgb")
        self._log.frames.append(np.asarray(render_rgb(self.frame_size, self.frame_size)))
        self._log.frame_steps.append(self.steps)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.steps = 0
        self._log = StepLog(initial_obs_digest=_digest(obs))
        if self.record_frames:
            self._frame()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self._log.actions.append(np.array(action, dtype=np.float32))
        self._log.rewards.append(float(reward))
        self._log.success.append(bool(info.get("success", False)))
        if self.record_frames:
            self._frame()
        return obs, reward, terminated, truncated, info

    def pop(self) -> StepLog:
        log, self._log = self._log, StepLog()
        return log


def _digest(obs) -> str:
    """A short hash of an observation (dict of arrays or an array): equal states, equal hashes."""
    sha = hashlib.sha1()
    for key in sorted(obs) if isinstance(obs, dict) else [None]:
        value = np.ascontiguousarray(obs[key] if key is not None else obs)
        sha.update(f"{key}{value.dtype}{value.shape}".encode())
        sha.update(value.tobytes())
    return sha.hexdigest()[:16]


def _zeros_like(space: gym.Space):
    if isinstance(space, gym.spaces.Dict):
        return {k: _zeros_like(s) for k, s in space.spaces.items()}
    return np.zeros(space.shape, dtype=space.dtype)


def _describe(exc: BaseException) -> str:
    """`Type: message (file:line)` of the innermost frame: one line for results.json."""
    frame = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" ({frame.filename.rsplit('/', 1)[-1]}:{frame.lineno})" if frame else ""
    return f"{type(exc).__name__}: {exc}{where}"


class EpisodeGuard(gym.Wrapper):
    """Outermost worker wrapper: crash -> finished episode with `info["error"]`; no-op after done.

    `build()` returns `(chunk_env, recorder)`; after a crash the env is rebuilt at the next reset,
    so one bad episode does not take the remaining ones down with it.
    """

    def __init__(self, build: Callable[[], tuple[gym.Env, StepRecorder]], video_seeds=()):
        env, self._recorder = build()
        super().__init__(env)
        self._build = build
        self._video_seeds = frozenset(video_seeds)
        self._broken = False
        self._done = True
        self._last_obs = None

    def _crashed(self, exc: BaseException, info: dict | None = None):
        self._broken, self._done = True, True
        obs = self._last_obs if self._last_obs is not None else _zeros_like(self.observation_space)
        info = dict(info or {})
        info["error"] = _describe(exc)
        info["step_log"] = self._recorder.pop()
        return obs, info

    def reset(self, *, seed=None, options=None):
        self._last_obs = None
        try:
            if self._broken:
                self.env.close()
                self.env, self._recorder = self._build()
                self._broken = False
            self._recorder.record_frames = seed in self._video_seeds
            obs, info = self.env.reset(seed=seed, options=options)
        except Exception as exc:  # noqa: BLE001 - any env failure becomes a failed episode
            return self._crashed(exc)
        self._done, self._last_obs = False, obs
        return obs, {**info, "step_log": self._recorder.pop()}

    def step(self, action):
        if self._done:  # a row without an episode: vector envs step all rows together
            return self._last_obs, 0.0, True, False, {"idle": True}
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        except Exception as exc:  # noqa: BLE001
            obs, info = self._crashed(exc)
            return obs, 0.0, True, False, info
        self._done = bool(terminated or truncated)
        self._last_obs = obs
        return obs, reward, terminated, truncated, {**info, "step_log": self._recorder.pop()}


@dataclass
class ChunkEnvFactory:
    """Picklable env constructor for one worker (AsyncVectorEnv starts it in a new process).

    make_base: () -> the observation env (e.g. `functools.partial(make_env, task_id, ...)`);
    wrappers: applied to the base env in order (e.g. fault injection in tests).
    """

    make_base: Callable[[], gym.Env]
    n_obs_steps: int
    n_action_steps: int
    max_episode_steps: int
    video_seeds: Sequence[int] = ()
    frame_size: int = FRAME_SIZE
    wrappers: Sequence[Callable[[gym.Env], gym.Env]] = ()

    def _build(self) -> tuple[gym.Env, StepRecorder]:
        env = self.make_base()
        for wrap in self.wrappers:
            env = wrap(env)
        recorder = StepRecorder(env, frame_size=self.frame_size)
        chunk_env = ActionChunkWrapper(
            recorder, self.n_obs_steps, self.n_action_steps, self.max_episode_steps
        )
        return chunk_env, recorder

    def __call__(self) -> gym.Env:
        return EpisodeGuard(self._build, video_seeds=self.video_seeds)


# --------------------------------------------------------------------------- runner side
@dataclass
class EpisodeResult:
    """One finished episode (`frames` only for video episodes; `(step, frame, success_so_far)`)."""

    index: int
    seed: int
    success: bool = False
    steps_to_success: int | None = None
    episode_return: float = 0.0
    steps: int = 0
    n_chunks: int = 0
    error: str | None = None
    initial_obs_digest: str | None = None
    frames: list[tuple[int, np.ndarray, bool]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)  # every action executed, each (A,)
    chunk_starts: list[int] = field(default_factory=list)  # where each chunk begins in `actions`
    rewards: list[float] = field(default_factory=list)  # every env step's reward


@dataclass
class PolicyCall:
    """One timed policy call: batch rows, how many were warm, milliseconds."""

    batch: int
    n_warm: int
    ms: float


@dataclass
class ChunkEvent:
    """One episode's share of one policy call, handed to `run_episodes(on_chunk=...)`."""

    episode: int  # episode index
    step: int  # env steps of the episode before this chunk
    obs: dict[str, np.ndarray]  # what the policy saw, each (T_o, ...)
    chunk: np.ndarray  # (T_p, A): the predicted chunk
    n_executed: int  # how many of its actions the env executed
    warm: bool  # warm-started from a prior (else a cold start)
    ms: float  # latency of the (batched) call
    success: bool  # the episode has succeeded by the end of this chunk
    done: bool  # the episode ended with this chunk
    error: str | None = None


class EpisodeState:
    """Per-row bookkeeping for the episode being played: noise, executed actions, last chunk."""

    def __init__(self, index: int, seed: int, horizon: int):
        self.result = EpisodeResult(index=index, seed=seed + index)
        self.rng = np.random.default_rng([seed, index])
        self.horizon = horizon
        self.executed = self.result.actions  # every action executed so far, each (A,)
        self.last_chunk: np.ndarray | None = None  # (T_p, A)
        self.last_chunk_executed = 0

    def prior(self, kind: str) -> np.ndarray | None:
        """The warm-start prior (T_p, A), or None for the cold first chunk of the episode."""
        return warm_start_prior(
            kind, self.executed, self.last_chunk, self.last_chunk_executed, self.horizon
        )

    def absorb(self, chunk: np.ndarray, log: StepLog) -> None:
        """Book the chunk just predicted and the env steps it produced."""
        r = self.result
        self.last_chunk = chunk
        self.last_chunk_executed = len(log.actions)
        self.result.chunk_starts.append(len(self.executed))
        self.executed.extend(log.actions)
        r.n_chunks += 1
        self._absorb_steps(log)

    def _absorb_steps(self, log: StepLog) -> None:
        r = self.result
        r.rewards.extend(log.rewards)
        for i, (reward, success) in enumerate(zip(log.rewards, log.success, strict=True)):
            r.episode_return += reward
            if success and not r.success:
                r.success, r.steps_to_success = True, r.steps + i + 1
        r.steps += len(log.actions)
        for step, frame in zip(log.frame_steps, log.frames, strict=True):
            r.frames.append((step, frame, r.success and step >= (r.steps_to_success or 0)))

    def start(self, log: StepLog | None) -> None:
        if log is not None:
            self.result.initial_obs_digest = log.initial_obs_digest
            self._absorb_steps(log)


def make_vector_env(factory: ChunkEnvFactory, workers: int) -> gym.vector.VectorEnv:
    """SyncVectorEnv for one worker, else AsyncVectorEnv (one spawned process per worker)."""
    fns = [factory] * workers
    if workers == 1:
        return SyncVectorEnv(fns, autoreset_mode=AutoresetMode.DISABLED)
    # spawn, not fork: MuJoCo's GL context and torch's thread pools do not survive a fork
    return AsyncVectorEnv(fns, context="spawn", autoreset_mode=AutoresetMode.DISABLED)


def _info_at(infos: dict, key: str, row: int):
    if key in infos and infos[f"_{key}"][row]:
        return infos[key][row]
    return None


def _call_policy(policy, obs: dict, priors: list, noise: np.ndarray):
    """One batched policy call; cold rows get no prior (all-cold batches pass prior=None)."""
    mask = np.array([p is not None for p in priors])
    if not mask.any():
        return policy(obs, None, noise)
    prior = np.stack([p if p is not None else np.zeros_like(noise[0]) for p in priors])
    if mask.all():
        return policy(obs, prior.astype(np.float32), noise)
    return policy(obs, prior.astype(np.float32), noise, prior_mask=mask)


class _Rollout:
    """The runner's loop state: which episode each vector-env row plays, results, timed calls."""

    def __init__(
        self, policy, envs, episodes: int, seed: int, workers: int, on_episode_end, on_chunk=None
    ):
        self.policy, self.envs = policy, envs
        self.episodes, self.seed, self.workers = episodes, seed, workers
        self.on_episode_end, self.on_chunk = on_episode_end, on_chunk
        self.use_prior = bool(getattr(policy, "warmup", False))
        self.prior_kind = getattr(policy, "warmup_prior", "history")
        self.horizon = int(policy.horizon)
        self.chunk_len = envs.single_action_space.shape[0]  # what one chunk-env step takes
        self.action_dim = int(getattr(policy, "action_dim", envs.single_action_space.shape[-1]))
        self.results: list[EpisodeResult] = []
        self.calls: list[PolicyCall] = []
        self.rows: list[EpisodeState | None] = [None] * workers
        self.next_episode = 0
        self.obs: dict[str, np.ndarray] = {}

    def assign(self, mask: np.ndarray) -> None:
        """Reset the masked rows into their next episodes (or leave them idle)."""
        seeds: list[int | None] = [None] * self.workers
        for r in np.flatnonzero(mask):
            if self.next_episode < self.episodes:
                self.rows[r] = EpisodeState(self.next_episode, self.seed, self.horizon)
                seeds[r] = self.seed + self.next_episode
                self.next_episode += 1
            else:
                self.rows[r] = None
                mask[r] = False
        if not mask.any():
            return
        new_obs, infos = self.envs.reset(seed=seeds, options={"reset_mask": mask.copy()})
        for r in np.flatnonzero(mask):
            self.rows[r].start(_info_at(infos, "step_log", r))
            if (error := _info_at(infos, "error", r)) is not None:
                self.finish(r, error)
        self.obs = {k: v.copy() for k, v in new_obs.items()}

    def finish(self, r: int, error: str | None = None) -> None:
        state = self.rows[r]
        if error is not None:  # a crashed episode counts as failed, whatever it reached
            state.result.error = error
            state.result.success, state.result.steps_to_success = False, None
        self.results.append(state.result)
        self.rows[r] = None
        if self.on_episode_end is not None:
            self.on_episode_end(state.result)

    def refill(self) -> list[int]:
        """Give idle rows their next episodes; the rows that play one now."""
        # rows whose reset crashed were finished in assign(); refill them too
        while (empty := np.array([s is None for s in self.rows])).any() and (
            self.next_episode < self.episodes
        ):
            self.assign(empty)
        return [r for r in range(self.workers) if self.rows[r] is not None]

    def step(self, active: list[int]) -> None:
        """One policy call for the active rows and one chunk-env step of every row."""
        states = [self.rows[r] for r in active]
        batch_obs = {k: v[active] for k, v in self.obs.items()}  # (B, T_o, ...)
        priors = [s.prior(self.prior_kind) if self.use_prior else None for s in states]
        noise = np.stack([s.rng.standard_normal((self.horizon, self.action_dim)) for s in states])
        noise = noise.astype(np.float32)  # (B, T_p, A)
        t0 = time.perf_counter()
        chunks = np.asarray(_call_policy(self.policy, batch_obs, priors, noise), dtype=np.float32)
        ms = (time.perf_counter() - t0) * 1e3
        self.calls.append(PolicyCall(len(active), sum(p is not None for p in priors), ms))

        actions = np.zeros((self.workers, self.chunk_len, chunks.shape[-1]), dtype=np.float32)
        actions[active] = chunks[:, : self.chunk_len]
        new_obs, _, terminated, truncated, infos = self.envs.step(actions)
        self.obs = {k: v.copy() for k, v in new_obs.items()}
        ended = np.zeros(self.workers, dtype=bool)
        for i, r in enumerate(active):
            state, steps_before = self.rows[r], self.rows[r].result.steps
            state.absorb(chunks[i], _info_at(infos, "step_log", r) or StepLog())
            error = _info_at(infos, "error", r)
            ended[r] = error is not None or bool(terminated[r] or truncated[r])
            if self.on_chunk is not None:
                row_obs = {k: v[i] for k, v in batch_obs.items()}
                self.on_chunk(ChunkEvent(state.result.index, steps_before, row_obs, chunks[i],
                                         state.last_chunk_executed, priors[i] is not None, ms,
                                         state.result.success and error is None, bool(ended[r]),
                                         error))  # fmt: skip
            if ended[r]:
                self.finish(r, error)
        if ended.any():
            self.assign(ended)


def run_episodes(
    policy,
    factory: ChunkEnvFactory,
    episodes: int,
    seed: int = 0,
    workers: int = 1,
    on_episode_end: Callable[[EpisodeResult], None] | None = None,
    on_chunk: Callable[[ChunkEvent], None] | None = None,
) -> tuple[list[EpisodeResult], list[PolicyCall]]:
    """Play `episodes` episodes with `policy` on `workers` envs; results ordered by episode index.

    policy: the runner callable `policy(obs, prior, noise[, prior_mask]) -> (B, T_p, A)` with
    attributes `n_obs_steps, horizon, n_action_steps` and optionally `action_dim`, `warmup`
    (pass priors at all) and `warmup_prior` ("history" | "plan").
    on_chunk: called with a `ChunkEvent` for every episode's share of every policy call.
    """
    if seed < 0:
        raise ValueError("seed must be >= 0")
    workers = max(1, min(workers, episodes))
    envs = make_vector_env(factory, workers)
    try:
        rollout = _Rollout(policy, envs, episodes, seed, workers, on_episode_end, on_chunk)
        rollout.assign(np.ones(workers, dtype=bool))
        while active := rollout.refill():
            rollout.step(active)
        rollout.results.sort(key=lambda res: res.index)
        return rollout.results, rollout.calls
    finally:
        envs.close()

"""Observation history and action-chunk execution, as a diffusion policy sees an env."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from fastdp.errors import FastDPError


def check_action_steps(action_steps: int, horizon: int, name: str) -> None:
    """FastDPError (one line, naming `name`) unless 1 <= action_steps <= the chunk's T_p."""
    if not 1 <= action_steps <= horizon:
        raise FastDPError(f"{name} must be 1 to T_p={horizon}, not {action_steps}")


def _stack_space(space: gym.spaces.Space, n: int) -> gym.spaces.Space:
    """The space of `n` observations of `space` stacked on a new first axis."""
    if isinstance(space, gym.spaces.Dict):
        return gym.spaces.Dict({k: _stack_space(s, n) for k, s in space.spaces.items()})
    if isinstance(space, gym.spaces.Box):
        low = np.repeat(space.low[None], n, axis=0)
        high = np.repeat(space.high[None], n, axis=0)
        return gym.spaces.Box(low, high, dtype=space.dtype)
    raise TypeError(f"cannot stack observation space {space}")


class ActionChunkWrapper(gym.Wrapper):
    """Stack the last `n_obs_steps` observations and execute action chunks.

    Observation: every key (or the array) stacked on a new first axis of length `n_obs_steps`,
    oldest first; at reset the first observation is repeated. `step(chunk)` takes a chunk
    (k, A) and executes its first min(k, n_action_steps) actions, stopping early when the env
    terminates or truncates, or when `max_episode_steps` env steps have run in this episode.
    Reward is the sum over executed steps; `info` is the last step's, with `success` true if
    any executed step succeeded and `steps_executed` the number of actions executed.
    """

    def __init__(
        self,
        env: gym.Env,
        n_obs_steps: int,
        n_action_steps: int,
        max_episode_steps: int | None = None,
    ):
        super().__init__(env)
        if n_obs_steps < 1 or n_action_steps < 1:
            raise ValueError("n_obs_steps and n_action_steps must be at least 1")
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError("ActionChunkWrapper needs a Box action space")
        self.n_obs_steps = int(n_obs_steps)
        self.n_action_steps = int(n_action_steps)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.observation_space = _stack_space(env.observation_space, self.n_obs_steps)
        self.action_space = _stack_space(env.action_space, self.n_action_steps)
        self._history: deque = deque(maxlen=self.n_obs_steps)
        self._elapsed_steps = 0

    def _stacked(self):
        first = self._history[0]
        if isinstance(first, dict):
            return {k: np.stack([obs[k] for obs in self._history]) for k in first}
        return np.stack(list(self._history))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._history.clear()
        self._history.extend([obs] * self.n_obs_steps)
        self._elapsed_steps = 0
        return self._stacked(), info

    def step(self, chunk):
        chunk = np.asarray(chunk)
        if chunk.ndim == 1:  # a single action
            chunk = chunk[None]
        total_reward = 0.0
        success = False
        terminated = truncated = False
        info: dict = {}
        executed = 0
        for action in chunk[: self.n_action_steps]:
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._history.append(obs)
            self._elapsed_steps += 1
            executed += 1
            total_reward += float(reward)
            success = success or bool(info.get("success", False))
            if self.max_episode_steps is not None and self._elapsed_steps >= self.max_episode_steps:
                truncated = True
            if terminated or truncated:
                break
        info = dict(info, success=success, steps_executed=executed)
        return self._stacked(), total_reward, bool(terminated), bool(truncated), info

"""Noise on the executed actions, for collecting demonstrations that show corrections (DART).

An expert's demonstration never leaves the expert's path, so it never shows how to come back to
it. `ActionNoise` makes the env execute each action plus Gaussian noise while the collector
records the action the expert chose: DART (Laskey et al., "DART: Noise Injection for Robust
Imitation Learning", CoRL 2017). The expert acts from the state it is in, so it keeps correcting
the noise. The noise of an episode comes from the seed of its reset, so a collection stays
reproducible.

`derived_seed(seed, k)` is the one formula for seeds derived from a seed: a collection attempt's
env seed and an Adroit expert restart's noise stream.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastdp.errors import FastDPError

NOISE_STREAM = 777  # the episode's noise generator: default_rng([reset seed, NOISE_STREAM])


def derived_seed(seed: int, k: int) -> int:
    """Seed number `k` derived from `seed`, a function of (seed, k) only: the env seed of a
    collection attempt (`fastdp.sources.collect.attempt_seed`) and the noise stream of an Adroit
    expert's restart (`fastdp.envs.adroit_expert.noise_stream`) both come from here."""
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def check_std(std: float, name: str) -> None:
    """FastDPError naming `name` (the flag or spec key) unless 0 <= std <= 1 (action units)."""
    if not 0.0 <= std <= 1.0:
        raise FastDPError(f"{name} must be in [0, 1], got {std}")


class ActionNoise(gym.Wrapper):
    """Execute action + N(0, std) noise, clipped to the action space (std in action units)."""

    def __init__(self, env: gym.Env, std: float) -> None:
        super().__init__(env)
        self.std = float(std)
        self._rng = np.random.default_rng([0, NOISE_STREAM])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), NOISE_STREAM])
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        action = np.asarray(action)
        noisy = action + self._rng.normal(0.0, self.std, action.shape)
        space = self.env.action_space
        return self.env.step(np.clip(noisy, space.low, space.high).astype(action.dtype))

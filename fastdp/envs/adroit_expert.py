"""The Adroit expert: sampling-based MPC (`fastdp.envs.mpc`) with the task costs of
`fastdp.envs.adroit_costs`, planning on a private copy of the task's env.

`expert.reset(seed)` starts an episode (the plan holds the hand's current pose; the sampling
noise comes from `seed`), `expert.act(full_state)` restores `info["full_state"]` into the
private env (scene parameters included), plans from its physics state and returns the action.
The env the data is recorded in is never touched.

With `restarts` R > 0 the first `act()` of an episode first plays the episode privately, in a
second copy of the env reset with the same seed, with noise stream 0 (the one R = 0 plays), and
when the env's success flag never rises, with streams 1 .. R in turn; the episode is then
planned live with the first stream that succeeded (stream 0 if none did). The physics being
deterministic, the live episode repeats the private one step for step in an env reset with the
seed given to `reset()` and stepped with the returned actions, as `fastdp collect` does.
"""

from __future__ import annotations

import time

import numpy as np

from fastdp.envs.adroit import AdroitTaskEnv, adroit_task
from fastdp.envs.adroit_costs import task_cost
from fastdp.envs.mpc import MPCConfig, MPCPlanner
from fastdp.envs.noise import derived_seed
from fastdp.errors import FastDPError

EXPERT_NAME = "AdroitMPCExpert"

# Per-task defaults, each tuned on a few seeded episodes (docs/adroit.md,
# benchmarks/adroit_expert.py): a 0.2 s horizon and wide noise (0.6) found the door's push and the
# ball's lift that shorter, narrower searches missed; the hammer's grasp-lift-swing needs 0.3 s
# (16 of 20 seeds against 9 of 20 at 0.2 s), and counting the swing only with the palm within
# 5 cm of the handle (hold_radius) makes every demonstration take the handle the same way; with
# 48 samples that succeeds on 18 of 20 (15 of 20 with 32); pen keeps its own planner, which
# turns the pen on 11 of 20 seeds whatever its costs and settings. restarts=8 turns 16 of those
# 20, but FastDP trained on its 10 demonstrations did no better (two seeds: -4 points; they
# cover other goals), so no task restarts by default (docs/adroit.md).
DEFAULT_CONFIGS: dict[str, MPCConfig] = {
    "door": MPCConfig(samples=64, horizon=20, knots=3, noise_std=0.6, replan_every=2),
    "relocate": MPCConfig(samples=32, horizon=20, knots=3, noise_std=0.6, replan_every=2),
    "hammer": MPCConfig(
        samples=48, horizon=30, knots=4, noise_std=0.6, replan_every=2, hold_radius=0.05
    ),
    "pen": MPCConfig(samples=24, horizon=10, knots=3, noise_std=0.2, replan_every=1),
}


def noise_stream(seed: int, k: int) -> int:
    """The planner seed of restart `k` of the episode with env seed `seed` (k = 0: the seed)."""
    if k == 0:
        return int(seed)
    return derived_seed(seed, k)


def expert_config(task_name: str, overrides: dict[str, object] | None = None) -> MPCConfig:
    """The task's default MPCConfig with `overrides` applied (FastDPError for bad values)."""
    name = adroit_task(task_name).name
    config = DEFAULT_CONFIGS[name].with_overrides(overrides)
    if config.hold_radius > 0 and name != "hammer":
        raise FastDPError(f"expert setting hold_radius applies to hammer only, not to {name}")
    return config


class AdroitMPCExpert:
    """MPC on the true dynamics: `act(full_state) -> action (A,) float32` in [-1, 1]."""

    name = EXPERT_NAME

    def __init__(self, task_name: str, config: MPCConfig | None = None):
        self.task = adroit_task(task_name)
        self.config = (config or DEFAULT_CONFIGS[self.task.name]).validated()
        self.env = AdroitTaskEnv(self.task, max_episode_steps=self.task.max_episode_steps)
        self.env.reset(seed=0)
        sim = self.env.unwrapped
        cost, self.probe, self.success_fn = task_cost(
            self.task.name, sim.model, self.config.hold_radius
        )
        self.planner = MPCPlanner(
            sim.model, sim.act_mean, sim.act_rng, sim.frame_skip, cost, self.config
        )
        # for the benchmark: wall time of each act() (the restarts' search left out) and of
        # each episode's search; per attempt of the last search, its stream and success step
        self.plan_seconds: list[float] = []
        self.search_seconds: list[float] = []
        self.search_log: list[dict] = []
        self._world = None  # the env the restarts' private episodes are played in
        self._seed = 0
        self._started = False

    def reset(self, seed: int) -> None:
        """Start an episode; the expert's sampling noise is a function of `seed` only."""
        self._seed = int(seed)
        self._started = False
        self.search_log = []

    def act(self, full_state: np.ndarray) -> np.ndarray:
        full_state = np.asarray(full_state, dtype=np.float64)
        if not self._started:
            stream = self._seed
            if self.config.restarts > 0:
                start = time.perf_counter()
                stream = self._search(full_state)
                self.search_seconds.append(time.perf_counter() - start)
            self._start(full_state, stream)
        start = time.perf_counter()
        action = self._plan(full_state)
        self.plan_seconds.append(time.perf_counter() - start)
        return action

    def _start(self, full_state: np.ndarray, stream: int) -> None:
        self.env.restore(full_state)
        self.planner.reset(self.hold_action(), seed=stream)
        self._started = True

    def _plan(self, full_state: np.ndarray) -> np.ndarray:
        self.env.restore(full_state)
        action = self.planner.step(self.planner.physics_state(self.env.unwrapped.data))
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _search(self, full_state: np.ndarray) -> int:
        """The first of the noise streams 0 .. restarts whose private episode succeeds."""
        for k in range(self.config.restarts + 1):
            stream = noise_stream(self._seed, k)
            steps = self._private_episode(full_state, stream)
            self.search_log.append({"restart": k, "success_step": steps})
            if steps is not None:
                return stream
        return self._seed

    def _private_episode(self, full_state: np.ndarray, stream: int) -> int | None:
        """Play an episode with noise `stream` in the private world env; the number of env steps
        up to and with its first success, or None."""
        if self._world is None:
            self._world = AdroitTaskEnv(self.task, max_episode_steps=self.task.max_episode_steps)
        _, info = self._world.reset(seed=self._seed)  # the recorded env's start, bit for bit
        if not np.array_equal(info["full_state"], full_state):  # started otherwise: from here
            self._world.restore(full_state)
            info = {"full_state": self._world.full_state()}
        self._start(full_state, stream)
        for step in range(1, self.task.max_episode_steps + 1):
            _, _, terminated, truncated, info = self._world.step(self._plan(info["full_state"]))
            if info["success"]:
                return step
            if terminated or truncated:
                break
        return None

    def hold_action(self) -> np.ndarray:
        """The normalized action whose position targets are the current joint angles."""
        sim = self.env.unwrapped
        model = sim.model
        joints = model.actuator_trnid[:, 0]
        qpos = sim.data.qpos[model.jnt_qposadr[joints]]
        return np.clip((qpos - sim.act_mean) / sim.act_rng, -1.0, 1.0)

    def close(self) -> None:
        self.planner.close()
        self.env.close()
        if self._world is not None:
            self._world.close()

    def __repr__(self) -> str:
        return f"AdroitMPCExpert({self.task.name}, {self.config})"

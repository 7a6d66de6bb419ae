"""The Adroit expert: sampling-based MPC (`fastdp.envs.mpc`) with the task costs of
`fastdp.envs.adroit_costs`, planning on a private copy of the task's env.

`expert.reset(seed)` starts an episode (the plan holds the hand's current pose; the sampling
noise comes from `seed`), `expert.act(full_state)` restores `info["full_state"]` into the
private env (scene parameters included), plans from its physics state and returns the action.
The env the data is recorded in is never touched.
"""

from __future__ import annotations

import time

import numpy as np

from fastdp.envs.adroit import AdroitTaskEnv, adroit_task
from fastdp.envs.adroit_costs import task_cost
from fastdp.envs.mpc import MPCConfig, MPCPlanner
from fastdp.errors import FastDPError

EXPERT_NAME = "AdroitMPCExpert"

# Per-task defaults, each tuned on a few seeded episodes (docs/adroit.md,
# benchmarks/adroit_expert.py): a 0.2 s horizon and wide noise (0.6) found the door's push and the
# ball's lift that shorter, narrower searches missed; the hammer's grasp-lift-swing needs 0.3 s
# (16 of 20 seeds against 9 of 20 at 0.2 s), and counting the swing only with the palm within
# 5 cm of the handle (hold_radius) makes every demonstration take the handle the same way; with
# 48 samples that succeeds on 18 of 20 (15 of 20 with 32); pen keeps its own.
DEFAULT_CONFIGS: dict[str, MPCConfig] = {
    "door": MPCConfig(samples=64, horizon=20, knots=3, noise_std=0.6, replan_every=2),
    "relocate": MPCConfig(samples=32, horizon=20, knots=3, noise_std=0.6, replan_every=2),
    "hammer": MPCConfig(
        samples=48, horizon=30, knots=4, noise_std=0.6, replan_every=2, hold_radius=0.05
    ),
    "pen": MPCConfig(samples=24, horizon=10, knots=3, noise_std=0.2, replan_every=1),
}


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
        self.plan_seconds: list[float] = []  # wall time of each act(), for the benchmark
        self._seed = 0

    def reset(self, seed: int) -> None:
        """Start an episode; the expert's sampling noise is a function of `seed` only."""
        self._seed = int(seed)
        self._started = False

    def act(self, full_state: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        self.env.restore(np.asarray(full_state, dtype=np.float64))
        sim = self.env.unwrapped
        if not getattr(self, "_started", False):
            self.planner.reset(self.hold_action(), seed=self._seed)
            self._started = True
        action = self.planner.step(self.planner.physics_state(sim.data))
        self.plan_seconds.append(time.perf_counter() - start)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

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

    def __repr__(self) -> str:
        return f"AdroitMPCExpert({self.task.name}, {self.config})"

"""Sampling-based model-predictive control on `mujoco.rollout` (MPPI / predictive sampling).

The plan is `horizon` env steps of normalized actions in [-1, 1] (zero-order hold over the
env's `frame_skip` physics steps). Each iteration samples `samples - 1` perturbations of the
nominal plan at `knots` evenly spaced knots (linear in between, so the noise is smooth), rolls
all of them and the nominal itself out from the current physics state with `mujoco.rollout` on
the planner's own MjData, scores them with a task cost, and replaces the nominal by the MPPI
average (temperature > 0) or the best sample (temperature 0). After an env step the plan shifts
by one step (the last action repeats), which warm-starts the next search.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fastdp.errors import FastDPError

MAX_THREADS = 2  # rollouts share the machine with rendering and other jobs
MAX_RESTARTS = 20  # each restart can cost a whole episode of planning


def physics_state(model, data) -> np.ndarray:
    """The full physics state (mjSTATE_FULLPHYSICS) of `data`: what `mujoco.rollout` takes and
    `adroit_costs.Probe` reads."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


@dataclass(frozen=True)
class MPCConfig:
    """Planner knobs; `fastdp collect --expert-config KEY=VALUE` overrides any of them.

    A knob added later gets a class default that plans as before it existed, so a dataset
    recorded without it reads as collected with that default (`recorded_settings`)."""

    samples: int = 32  # K rollouts per iteration, the nominal plan included
    horizon: int = 16  # H env steps looked ahead
    iterations: int = 1  # searches per env step (each warm-started by the last)
    knots: int = 4  # noise knots over the horizon (1: one constant offset per sample)
    noise_std: float = 0.2  # perturbation std in normalized action units
    temperature: float = 0.1  # MPPI temperature, relative to the cost spread; 0: best sample
    replan_every: int = 1  # env steps executed from one plan before the next search
    threads: int = 1  # mujoco.rollout threads (at most MAX_THREADS)
    # cost weight of the mean squared change of the action per env step along a plan, from the
    # last executed action on (0: off); smoother demonstrations, at some cost in reactivity
    smoothness: float = 0.0
    # hammer: the head-to-nail and nail terms of the cost count only while the palm is within
    # this distance (m) of the handle, so the plan grasps before it swings (0: always counted)
    hold_radius: float = 0.0
    # the expert, not the planner: before an episode, try up to this many other noise streams
    # in a private copy of the episode when the first one fails, and play the first that succeeds
    # (0: play the first stream, as before this knob existed; AdroitMPCExpert)
    restarts: int = 0

    def validated(self) -> MPCConfig:
        """This config, or FastDPError naming the first impossible value."""
        positive = ("samples", "horizon", "iterations", "knots", "replan_every", "threads")
        for name in positive:
            if getattr(self, name) < 1:
                raise FastDPError(f"expert {name} must be at least 1, got {getattr(self, name)}")
        if not (0 <= self.restarts <= MAX_RESTARTS):
            raise FastDPError(f"expert restarts must be 0 to {MAX_RESTARTS}, got {self.restarts}")
        if self.samples < 2:
            raise FastDPError(f"expert samples must be at least 2, got {self.samples}")
        if self.knots > self.horizon:
            raise FastDPError(
                f"expert knots ({self.knots}) cannot exceed the horizon ({self.horizon})"
            )
        if self.replan_every > self.horizon:
            raise FastDPError(
                f"expert replan_every ({self.replan_every}) cannot exceed the horizon "
                f"({self.horizon})"
            )
        if self.threads > MAX_THREADS:
            raise FastDPError(f"expert threads must be at most {MAX_THREADS}, got {self.threads}")
        if not (0.0 < self.noise_std <= 2.0):
            raise FastDPError(f"expert noise_std must be in (0, 2], got {self.noise_std}")
        if not (0.0 <= self.temperature < float("inf")):
            raise FastDPError(f"expert temperature must be >= 0, got {self.temperature}")
        if not (0.0 <= self.smoothness < float("inf")):
            raise FastDPError(f"expert smoothness must be >= 0, got {self.smoothness}")
        if not (0.0 <= self.hold_radius <= 1.0):
            raise FastDPError(f"expert hold_radius must be in [0, 1] m, got {self.hold_radius}")
        return self

    def with_overrides(self, overrides: dict[str, object] | None) -> MPCConfig:
        """A copy with `overrides` (strings from the CLI or numbers) applied and validated."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        values = {}
        for key, raw in (overrides or {}).items():
            if key not in fields:
                raise FastDPError(
                    f"unknown expert setting '{key}'; known: {', '.join(sorted(fields))}"
                )
            kind = int if fields[key].type in ("int", int) else float
            try:
                value = kind(raw)
                if kind is int and isinstance(raw, float) and raw != value:
                    raise ValueError
            except (TypeError, ValueError):
                raise FastDPError(
                    f"expert setting {key} must be {'an integer' if kind is int else 'a number'}"
                    f", got {raw!r}"
                ) from None
            values[key] = value
        return dataclasses.replace(self, **values).validated()


# cost(states (K, H, nstate) at the end of each env step) -> (K,) total cost of each sample
CostFn = Callable[[np.ndarray], np.ndarray]


class MPCPlanner:
    """Plans normalized actions for one MuJoCo model with `mujoco.rollout`.

    Args:
        model: the MjModel to plan with (read, never changed; scene parameters such as an
            object's position must already be those of the episode).
        ctrl_mean, ctrl_scale: ctrl = ctrl_mean + action * ctrl_scale (the env's mapping).
        frame_skip: physics steps per env step.
        cost: scores rollouts, see `CostFn`.
    """

    def __init__(self, model, ctrl_mean, ctrl_scale, frame_skip: int, cost: CostFn, config):
        import mujoco

        self.model, self.cost, self.config = model, cost, config.validated()
        self.ctrl_mean = np.asarray(ctrl_mean, dtype=np.float64)
        self.ctrl_scale = np.asarray(ctrl_scale, dtype=np.float64)
        self.frame_skip = int(frame_skip)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.datas = [mujoco.MjData(model) for _ in range(self.config.threads)]
        self._pool = None
        self.plan = np.zeros((self.config.horizon, model.nu))
        self.rng = np.random.default_rng(0)
        self._since_search = self.config.replan_every  # search at the first step
        self.last_action = self.plan[0].copy()  # what the smoothness term starts from

    def reset(self, initial_action: np.ndarray, seed: int) -> None:
        """Start an episode: a plan that holds `initial_action`, noise from `seed`."""
        self.plan = np.tile(np.clip(initial_action, -1.0, 1.0), (self.config.horizon, 1))
        self.rng = np.random.default_rng(seed)
        self._since_search = self.config.replan_every
        self.last_action = self.plan[0].copy()

    def physics_state(self, data) -> np.ndarray:
        """The full physics state of `data`, in the layout `mujoco.rollout` takes."""
        return physics_state(self.model, data)

    def step(self, state: np.ndarray) -> np.ndarray:
        """The action (nu,) to execute now from physics `state`; shifts the plan by one."""
        if self._since_search >= self.config.replan_every:
            for _ in range(self.config.iterations):
                self.search(state)
            self._since_search = 0
        action = self.plan[0].copy()
        self.last_action = action
        self.plan = np.concatenate([self.plan[1:], self.plan[-1:]])
        self._since_search += 1
        return action

    def search(self, state: np.ndarray) -> np.ndarray:
        """One sampling iteration from `state`: updates the plan, returns the (K,) costs."""
        cfg = self.config
        candidates = self.sample_plans()  # (K, H, nu), candidates[0] is the nominal
        states = self.rollout(state, candidates)  # (K, H, nstate)
        costs = np.asarray(self.cost(states), dtype=np.float64)
        if cfg.smoothness > 0:
            costs = costs + cfg.smoothness * self.action_change(candidates)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        best = int(np.argmin(costs))
        if cfg.temperature == 0 or not np.isfinite(costs).any():
            self.plan = candidates[best].copy()
        else:
            finite = np.isfinite(costs)
            spread = max(float(np.ptp(costs[finite])), 1e-9)
            weights = np.where(
                finite, np.exp(-(costs - costs[best]) / (cfg.temperature * spread)), 0
            )
            weights /= weights.sum()
            self.plan = np.clip(np.tensordot(weights, candidates, axes=1), -1.0, 1.0)
        return costs

    def action_change(self, plans: np.ndarray) -> np.ndarray:
        """(K,) mean squared change per env step of each plan (K, H, nu), the step from the last
        executed action included."""
        start = np.broadcast_to(self.last_action, (len(plans), 1, plans.shape[2]))
        steps = np.diff(np.concatenate([start, plans], axis=1), axis=1)
        return np.mean(steps**2, axis=(1, 2))

    def sample_plans(self) -> np.ndarray:
        """The nominal plan and K-1 smooth perturbations of it: (K, H, nu) in [-1, 1]."""
        cfg = self.config
        nu = self.plan.shape[1]
        knot_noise = self.rng.normal(0.0, cfg.noise_std, size=(cfg.samples - 1, cfg.knots, nu))
        if cfg.knots == 1:
            noise = np.repeat(knot_noise, cfg.horizon, axis=1)
        else:
            # linear interpolation between knots at t = 0 .. H-1: (H, knots) weights
            where = np.linspace(0, cfg.knots - 1, cfg.horizon)
            low = np.minimum(np.floor(where).astype(int), cfg.knots - 2)
            frac = where - low
            interp = np.zeros((cfg.horizon, cfg.knots))
            interp[np.arange(cfg.horizon), low] = 1 - frac
            interp[np.arange(cfg.horizon), low + 1] = frac
            noise = np.einsum("tk,skn->stn", interp, knot_noise)
        perturbed = np.clip(self.plan[None] + noise, -1.0, 1.0)
        return np.concatenate([self.plan[None], perturbed])

    def rollout(self, state: np.ndarray, plans: np.ndarray) -> np.ndarray:
        """Physics states at the end of each env step of each plan: (K, H, nstate)."""
        from mujoco import rollout

        ctrl = self.ctrl_mean + np.clip(plans, -1.0, 1.0) * self.ctrl_scale
        ctrl = np.repeat(ctrl, self.frame_skip, axis=1)  # zero-order hold over the frame skip
        initial = np.tile(state, (len(plans), 1))
        if self.config.threads == 1:
            states, _ = rollout.rollout(self.model, self.datas[0], initial, ctrl)
        else:
            if self._pool is None:
                self._pool = rollout.Rollout(nthread=self.config.threads)
            states, _ = self._pool.rollout(self.model, self.datas, initial, ctrl)
        return states[:, self.frame_skip - 1 :: self.frame_skip]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


def recorded_settings(recorded: dict) -> dict:
    """A dataset's recorded planner settings with the knobs added since filled in (their class
    defaults: what the planner did before they existed)."""
    return {**dataclasses.asdict(MPCConfig()), **recorded}

"""Where an Adroit policy's closed-loop episodes fail, stage by stage, beside its demonstrations.

    python benchmarks/adroit_failures.py RUN [--episodes 20] [--seed 0] [--setting cold-10]
                                         [--demos DATASET.zarr] [--workers 2] [--threads 1]
                                         [--out results.json]

The task is the run's. Plays the episodes as `fastdp eval` does (env seeds SEED, SEED + 1, ...:
the bench's `final` episodes with its default eval seed 0), then replays each episode's executed
actions in the state-only env with the same seed (deterministic physics, so the replay is the same
episode: the script stops if a replay's success flag differs) and reads the task's stages from the
simulator along the episode, with the names and sites of the expert's task cost
(`fastdp.envs.adroit_costs`):

- door: closest palm-handle distance, largest latch and hinge angles (success: hinge >= 1.35 rad);
- hammer: closest palm-handle distance, highest hammer lift, closest head-nail distance, closest
  nail-goal distance (success: nail within 1 cm of its goal); and the grasp: steps at which the
  hammer is held (2 cm or more above its start, touched by two or more hand bodies), those of
  them with the thumb on it, and the median finger flexion (0: straight, 1: bent by 1 rad, as in
  the expert's grasp cost) while the palm is within 7 cm of the hammer;
- pen: steps until the pen first leaves the palm (7.5 cm, the success radius), best pen-goal
  alignment (cosine; success: > 0.95 while held), best alignment while held.

With `--demos`, the same stages of the dataset's demonstrations, read from their recorded
`full_state` (no replay), so that a failure stage can be set beside what the demonstrations did.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np

from fastdp.envs.adroit_costs import GRASP_RADIUS, distance, finger_bend, pen_orientation
from fastdp.envs.mpc import physics_state

# stage: (its value over one episode, from the probe's (T, ...) readings; threshold; reached when
# the value is below or above it). Thresholds are what the successful demonstrations reach.
STAGES = {
    "door": {
        "reach_min": (lambda p: np.min(distance(p["S_grasp"], p["S_handle"])), 0.05, "below"),
        "latch_max": (lambda p: np.max(p["latch"]), 1.3, "above"),
        "hinge_max": (lambda p: np.max(p["door_hinge"]), 0.25, "above"),
    },
    "hammer": {
        "reach_min": (lambda p: np.min(distance(p["S_grasp"], p["Object"])), 0.1, "below"),
        "lift_max": (lambda p: np.max(p["Object"][:, 2] - p["Object"][0, 2]), 0.05, "above"),
        "head_nail_min": (lambda p: np.min(distance(p["tool"], p["S_target"])), 0.08, "below"),
        "nail_goal_min": (lambda p: np.min(distance(p["S_target"], p["nail_goal"])), 0.05, "below"),
        "held_steps": (lambda p: float(np.sum(_held_hammer(p))), 20, "above"),
        "thumb_steps": (lambda p: float(np.sum(p["thumb"] & _held_hammer(p))), 10, "above"),
        "flexion_near": (lambda p: _flexion_near(p), 0.5, "above"),
    },
    "pen": {
        "held_steps": (lambda p: _steps_held(p), 30, "above"),
        "align_max": (lambda p: np.max(_alignment(p)), 0.95, "above"),
        "align_held_max": (lambda p: np.max(np.where(_held(p), _alignment(p), -1)), 0.95, "above"),
    },
}


def _held(p: dict) -> np.ndarray:
    """Per step: the pen within the success radius (7.5 cm) of the palm's goal ball."""
    return distance(p["Object"], p["eps_ball"]) < 0.075


def _steps_held(p: dict) -> float:
    """Steps until the pen first leaves the palm (the episode's length if it never does)."""
    dropped = ~_held(p)
    return float(np.argmax(dropped) if dropped.any() else len(dropped))


def _held_hammer(p: dict) -> np.ndarray:
    """Per step: the hammer 2 cm or more above where it started and touched by two or more
    hand bodies (a grasp, or fingers hooked under the handle)."""
    return (p["Object"][:, 2] - p["Object"][0, 2] > 0.02) & (p["hand_bodies"] >= 2)


def _flexion_near(p: dict) -> float:
    """Median finger bend while the palm is within the grasp cost's radius (7 cm) of the hammer
    (at the closest step if it never is)."""
    flexion = finger_bend(p)
    reach = distance(p["S_grasp"], p["Object"])
    near = reach < GRASP_RADIUS
    return float(np.median(flexion[near]) if near.any() else flexion[np.argmin(reach)])


def _hand_contacts(model, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per state: how many hand bodies (palm, finger and thumb links) touch the hammer, and
    whether the thumb is one of them."""
    import mujoco

    from fastdp.envs.cloud_labels import subtree_bodies

    thumb, hand = (set(subtree_bodies(model, root).tolist()) for root in ("thbase", "palm"))
    hammer = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "Object")
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    count, with_thumb = np.zeros(len(states), dtype=int), np.zeros(len(states), dtype=bool)
    for i, state in enumerate(states):
        mujoco.mj_setState(model, data, state, spec)
        mujoco.mj_fwdPosition(model, data)  # kinematics and collision
        touching = set()
        for contact in data.contact[: data.ncon]:
            a, b = model.geom_bodyid[contact.geom1], model.geom_bodyid[contact.geom2]
            if hammer in (a, b):
                touching.add(int(b if a == hammer else a))
        count[i], with_thumb[i] = len(touching & hand), bool(touching & thumb)
    return count, with_thumb


def _alignment(p: dict) -> np.ndarray:
    pen, goal = pen_orientation(p)
    return np.sum(pen * goal, axis=-1)


def _probe(task: str, model):
    from fastdp.envs.adroit_costs import TASK_COSTS, Probe

    names, _, _ = TASK_COSTS[task]
    return Probe(model, **names)


def stages_of(task: str, probe, states: np.ndarray) -> dict:
    """The task's stage values over one episode's (T, nstate) physics states."""
    read = probe.read(states)
    if task == "hammer":
        read["hand_bodies"], read["thumb"] = _hand_contacts(probe.model, states)
    return {name: float(value(read)) for name, (value, _, _) in STAGES[task].items()}


def replay_stages(task: str, seed: int, actions: list[np.ndarray]) -> dict:
    """Stages and success of one episode, replayed from its seed and executed actions."""
    from fastdp.envs import make_env

    env = make_env(f"adroit/{task}", obs="state")
    env.reset(seed=seed)
    model, data = env.unwrapped.model, env.unwrapped.data
    probe = _probe(task, model)
    states, success = [physics_state(model, data)], False
    for action in actions:
        _, _, _, _, info = env.step(action)
        success |= bool(info.get("success", False))
        states.append(physics_state(model, data))
    env.close()
    return {**stages_of(task, probe, np.stack(states)), "success": success}


def demo_stages(task: str, dataset: Path) -> list[dict]:
    """Stages of each demonstration, from its recorded full_state at every step."""
    from fastdp.data import ReplayBuffer
    from fastdp.envs import make_env
    from fastdp.envs.adroit import restore_full_state

    buffer = ReplayBuffer.open(dataset)
    buffer.require_keys(["full_state"])
    env = make_env(f"adroit/{task}", obs="state")
    env.reset(seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data
    probe = _probe(task, model)
    full_states = buffer["full_state"]  # every step, loaded once
    rows, start = [], 0
    for end in buffer.episode_ends:
        states = []
        for full_state in full_states[start:end]:
            restore_full_state(env, np.asarray(full_state, dtype=np.float64))
            states.append(physics_state(model, data))
        rows.append(stages_of(task, probe, np.stack(states)))
        start = end
    env.close()
    return rows


def stage_counts(task: str, rows: list[dict]) -> dict:
    """How many of `rows` reached each stage's threshold, and each stage's median."""
    out = {}
    for name, (_, threshold, reached) in STAGES[task].items():
        values = np.array([row[name] for row in rows])
        hit = values < threshold if reached == "below" else values > threshold
        out[f"{name} {reached} {threshold}"] = int(hit.sum())
        out[f"{name} median"] = round(float(np.median(values)), 3) if len(values) else None
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="an Adroit run (or checkpoint) directory")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="env seed of the first episode")
    parser.add_argument("--setting", default="cold-10", help="inference setting (bench grammar)")
    parser.add_argument("--demos", type=Path, help="the run's demonstrations (zarr) to set beside")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the bench's: 1)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    import torch

    from fastdp.bench.settings import chunk_policy, parse_setting
    from fastdp.envs import make_env
    from fastdp.envs.registry import get_task
    from fastdp.policy import FastDPPolicy
    from fastdp.policy.checkpoint import read_run_config
    from fastdp.rollout.runner import ChunkEnvFactory, run_episodes

    torch.set_num_threads(args.threads)  # the summation order, hence the episodes, depend on it
    policy = FastDPPolicy.from_pretrained(args.run, device="cpu")
    cfg, run_config = policy.config, read_run_config(args.run)
    spec = get_task(run_config.get("task") or "")
    if spec.suite != "adroit":
        raise SystemExit(f"{args.run} was trained on {spec.id}, not an Adroit task")
    task = spec.id.split("/")[1]
    make_base = functools.partial(make_env, spec.id, camera=run_config.get("camera"))
    factory = ChunkEnvFactory(
        make_base=make_base, n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps, max_episode_steps=spec.max_episode_steps,
    )  # fmt: skip
    runner = chunk_policy(policy, parse_setting(args.setting), "cpu")
    results, _ = run_episodes(runner, factory, args.episodes, seed=args.seed, workers=args.workers)
    rows = []
    for result in results:
        stages = replay_stages(task, result.seed, result.actions)
        if stages["success"] != result.success:
            raise SystemExit(f"episode seed {result.seed}: the replay is not the same episode")
        rows.append({"seed": result.seed, **stages})
    failed = [r for r in rows if not r["success"]]
    summary = {
        "run": str(args.run), "task": spec.id, "setting": args.setting, "episodes": len(rows),
        "successes": len(rows) - len(failed),
        "failed": {"episodes": len(failed), **stage_counts(task, failed)},
    }  # fmt: skip
    if args.demos:
        demos = demo_stages(task, args.demos)
        summary["demos"] = {"dataset": str(args.demos), "episodes": len(demos)}
        summary["demos"] |= stage_counts(task, demos)
    for part in ("failed", "demos"):
        for key, value in summary.get(part, {}).items():
            print(f"{part:<7} {key:<28} {value}")
    summary["episodes_detail"] = rows
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


if __name__ == "__main__":
    main()

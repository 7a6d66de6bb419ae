"""Task costs of the Adroit MPC expert, from privileged simulator state.

Each cost reads the rollout states (K, H, nstate) of `mujoco.rollout` through `Probe`, which
recomputes the kinematics of every state on a scratch MjData to get site and body positions,
and returns a (K, H) running cost; `trajectory_cost` sums it over the horizon (the last step
weighted as `TERMINAL_WEIGHT` steps). Success thresholds are the envs' own.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

TERMINAL_WEIGHT = 4.0


class Probe:
    """Positions of named sites / bodies and joint angles along rollout states."""

    def __init__(self, model, sites=(), bodies=(), joints=()):
        import mujoco

        self.model = model
        self.data = mujoco.MjData(model)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        obj = mujoco.mjtObj
        self.site_ids = {s: mujoco.mj_name2id(model, obj.mjOBJ_SITE, s) for s in sites}
        self.body_ids = {b: mujoco.mj_name2id(model, obj.mjOBJ_BODY, b) for b in bodies}
        self.joint_qpos = {
            j: int(model.jnt_qposadr[mujoco.mj_name2id(model, obj.mjOBJ_JOINT, j)]) for j in joints
        }
        self.qpos_start = 1  # FULLPHYSICS: time, qpos, qvel, act, ...
        self.qvel_start = 1 + model.nq

    def read(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """{name: (..., 3) positions or (...) joint angles, 'qpos', 'qvel'} for states (..., S)."""
        import mujoco

        lead = states.shape[:-1]
        flat = states.reshape(-1, states.shape[-1])
        sites = list(self.site_ids.values())
        bodies = list(self.body_ids.values())
        site_xyz = np.empty((len(flat), len(sites), 3))
        body_xyz = np.empty((len(flat), len(bodies), 3))
        for i, state in enumerate(flat):
            mujoco.mj_setState(self.model, self.data, state, self.spec)
            mujoco.mj_kinematics(self.model, self.data)
            site_xyz[i] = self.data.site_xpos[sites]
            body_xyz[i] = self.data.xpos[bodies]
        out = {}
        for k, name in enumerate(self.site_ids):
            out[name] = site_xyz[:, k].reshape(*lead, 3)
        for k, name in enumerate(self.body_ids):
            out[name] = body_xyz[:, k].reshape(*lead, 3)
        qpos = states[..., self.qpos_start : self.qpos_start + self.model.nq]
        out["qpos"] = qpos
        out["qvel"] = states[..., self.qvel_start : self.qvel_start + self.model.nv]
        for name, adr in self.joint_qpos.items():
            out[name] = qpos[..., adr]
        return out


def distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between points along the last axis (metres for body positions)."""
    return np.linalg.norm(a - b, axis=-1)


def door_cost(p: dict[str, np.ndarray]) -> np.ndarray:
    """Palm to handle, latch turned, hinge towards fully open (1.57 rad).

    Once the door is ajar the palm has to leave the handle to push the door's inside, so
    the reach term fades as the hinge opens.
    """
    reach = distance(p["S_grasp"], p["S_handle"]) * np.clip((1.2 - p["door_hinge"]) / 0.6, 0.1, 1.0)
    latch = np.clip(1.0 - p["latch"], 0.0, None)
    hinge = np.clip(1.57 - p["door_hinge"], 0.0, None)
    return reach + 0.5 * latch + 10.0 * hinge + 1e-4 * np.sum(p["qvel"] ** 2, axis=-1)


def door_success(p: dict[str, np.ndarray]) -> np.ndarray:
    return p["door_hinge"] >= 1.35


# flexion joints of the four fingers and the thumb (0 = straight, 1.6 rad = bent)
FLEXION_JOINTS = ("FFJ2", "FFJ1", "MFJ2", "MFJ1", "RFJ2", "RFJ1", "LFJ2", "LFJ1", "THJ1")


GRASP_RADIUS = 0.07  # m, palm-object distance within which the grasp term wants the hand closed


def finger_bend(p: dict[str, np.ndarray]) -> np.ndarray:
    """How bent the hand is: the mean flexion of the fingers and thumb, each clipped to 1 rad
    (0: straight, 1: bent by 1 rad or more)."""
    flexion = np.stack([p[j] for j in FLEXION_JOINTS], axis=-1)
    return np.mean(np.clip(flexion, 0.0, 1.0), axis=-1)


def _grasp(p: dict[str, np.ndarray], reach: np.ndarray) -> np.ndarray:
    """Fingers open while the palm is further than GRASP_RADIUS (7 cm) from the object, closed
    within: how open the hand is near it plus, at 0.3, how bent it is away from it. A hand that
    closes on the way pushes the object instead of grasping it."""
    bent = finger_bend(p)
    return np.where(reach < GRASP_RADIUS, 1.0 - bent, 0.3 * bent)


def _reach_from_above(palm: np.ndarray, obj: np.ndarray, hover: float = 0.05) -> np.ndarray:
    """Palm to a point above the object that comes down as the palm comes over it (2 cm of
    height per cm of horizontal distance, at most `hover`): a palm that goes down to the table
    beside the object gets stuck there."""
    horizontal = np.linalg.norm(palm[..., :2] - obj[..., :2], axis=-1)
    above = obj.copy()
    above[..., 2] = above[..., 2] + np.clip(2.0 * horizontal, 0.0, hover)
    return distance(palm, above)


def relocate_cost(p: dict[str, np.ndarray]) -> np.ndarray:
    """Palm to the ball (from above), hand open on the way and closed at the ball, ball off the
    table and to the target."""
    reach = distance(p["S_grasp"], p["Object"])
    approach = _reach_from_above(p["S_grasp"], p["Object"])
    to_target = distance(p["Object"], p["target"])
    lifted = np.clip(0.1 - p["Object"][..., 2], 0.0, None)
    grasp = _grasp(p, reach)
    velocity = 1e-4 * np.sum(p["qvel"] ** 2, axis=-1)
    return approach + 0.5 * grasp + 3.0 * to_target + 2.0 * lifted + velocity


def relocate_success(p: dict[str, np.ndarray]) -> np.ndarray:
    return distance(p["Object"], p["target"]) < 0.1


HEAD_FAR = 0.5  # m, head-nail distance counted while the hammer is not held (hold_radius)
NAIL_OUT = 0.09  # m, the nail's distance from its goal before it is struck (the reset's ~0.091)


def hammer_cost(p: dict[str, np.ndarray], hold_radius: float = 0.0) -> np.ndarray:
    """Palm to the handle (from above), hammer lifted, head to the nail, nail driven in.

    With `hold_radius` > 0 the head and nail terms count only while the palm is within it of
    the handle (further away they are held at their worst: the head 0.5 m from the nail, the
    nail where it starts), so moving the hammer without the hand on it, fingertips hooked from
    7 cm away, earns nothing."""
    reach = distance(p["S_grasp"], p["Object"])
    approach = _reach_from_above(p["S_grasp"], p["Object"])
    grasp = _grasp(p, reach)
    head = distance(p["tool"], p["S_target"])
    nail = distance(p["S_target"], p["nail_goal"])
    if hold_radius > 0:
        off = reach >= hold_radius
        head = np.where(off, HEAD_FAR, head)
        nail = np.where(off, np.maximum(nail, NAIL_OUT), nail)
    lifted = np.clip(0.1 - p["Object"][..., 2], 0.0, None)
    velocity = 1e-4 * np.sum(p["qvel"] ** 2, axis=-1)
    return approach + 0.5 * grasp + 0.5 * lifted + head + 10.0 * nail + velocity


def hammer_success(p: dict[str, np.ndarray]) -> np.ndarray:
    return distance(p["S_target"], p["nail_goal"]) < 0.01


def pen_orientation(p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes (bottom to top) of the pen and of the goal pen, from a probe's positions."""
    pen = p["object_top"] - p["object_bottom"]
    goal = p["target_top"] - p["target_bottom"]
    pen = pen / np.linalg.norm(pen, axis=-1, keepdims=True)
    goal = goal / np.linalg.norm(goal, axis=-1, keepdims=True)
    return pen, goal


def pen_cost(p: dict[str, np.ndarray]) -> np.ndarray:
    """Pen axis to the goal axis, pen kept at the palm's goal ball (in the hand)."""
    pen, goal = pen_orientation(p)
    misalign = 1.0 - np.sum(pen * goal, axis=-1)
    position = distance(p["Object"], p["eps_ball"])
    dropped = np.clip(0.075 - p["Object"][..., 2], 0.0, None)
    return misalign + 2.0 * position + 20.0 * dropped + 1e-4 * np.sum(p["qvel"] ** 2, axis=-1)


def pen_success(p: dict[str, np.ndarray]) -> np.ndarray:
    pen, goal = pen_orientation(p)
    return (distance(p["Object"], p["eps_ball"]) < 0.075) & (np.sum(pen * goal, axis=-1) > 0.95)


# task -> (sites, bodies, joints) the cost reads, cost, success
TASK_COSTS: dict[str, tuple[dict[str, tuple[str, ...]], Callable, Callable]] = {
    "door": (
        {"sites": ("S_grasp", "S_handle"), "joints": ("latch", "door_hinge")},
        door_cost,
        door_success,
    ),
    "relocate": (
        {"sites": ("S_grasp", "target"), "bodies": ("Object",), "joints": FLEXION_JOINTS},
        relocate_cost,
        relocate_success,
    ),
    "hammer": (
        {
            "sites": ("S_grasp", "tool", "S_target", "nail_goal"),
            "bodies": ("Object",),
            "joints": FLEXION_JOINTS,
        },
        hammer_cost,
        hammer_success,
    ),
    "pen": (
        {
            "sites": ("object_top", "object_bottom", "target_top", "target_bottom", "eps_ball"),
            "bodies": ("Object",),
        },
        pen_cost,
        pen_success,
    ),
}


def trajectory_cost(running: np.ndarray) -> np.ndarray:
    """(K, H) running costs -> (K,): the mean over the horizon, the last step weighted more."""
    weights = np.ones(running.shape[-1])
    weights[-1] = TERMINAL_WEIGHT
    return running @ weights / weights.sum()


def task_cost(
    task: str, model, hold_radius: float = 0.0
) -> tuple[Callable[[np.ndarray], np.ndarray], Probe, Callable]:
    """(cost over rollout states (K, H, S) -> (K,), its Probe, success over probed values);
    `hold_radius`: the expert setting of that name (hammer only, see `hammer_cost`)."""
    names, running, success = TASK_COSTS[task]
    probe = Probe(model, **names)
    if hold_radius > 0:
        if task != "hammer":
            raise ValueError(f"hold_radius applies to hammer's cost only, not to {task}'s")
        running = functools.partial(hammer_cost, hold_radius=hold_radius)

    def cost(states: np.ndarray) -> np.ndarray:
        return trajectory_cost(running(probe.read(states)))

    return cost, probe, success

"""Meta-World v3 environments with DP3's camera set-up, and their scripted experts.

Seeding: Meta-World 3.1.1 envs built directly from their classes draw the object/goal placement
from `self.np_random` when `_freeze_rand_vec=False` and `seeded_rand_vec=True`; `env.seed(s)`
re-creates that generator. So `reset(seed=s)` gives the same placement for the same `s`, and
every reset without a seed continues the generator and gives a new placement (DP3 collects with
random initial states).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

# DP3 moves corner2 to this position (keeping its orientation), renders 128x128 depth, samples
# 512 points by FPS and runs 200-step episodes.
CAMERA_NAME = "corner2"
CAMERA_POS = (0.6, 0.295, 0.8)
MAX_EPISODE_STEPS = 200
# Workspace box in world coordinates (metres). The table top is the plane z = 0 inside a 12 cm
# rim (walls at x = -0.69, y = 0.20..0.22 and y = 0.98..1.0). The box starts just above the
# table and inside the near, side and back walls, so the 512 points go to the arm and the
# objects rather than to the table, the rim, the floor (z = -0.91) and the room behind.
CROP_LOW = (-0.66, 0.23, 0.003)
CROP_HIGH = (0.66, 0.975, 1.0)
AGENT_POS_DIM = 9
ACTION_DIM = 4


def metaworld_env_classes() -> dict[str, type]:
    """Meta-World's v3 env classes by env id ("assembly-v3", ...)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return dict(ALL_V3_ENVIRONMENTS)


def metaworld_expert_classes() -> dict[str, type]:
    """Meta-World's scripted policy classes by env id."""
    from metaworld.policies import ENV_POLICY_MAP

    return dict(ENV_POLICY_MAP)


def _flip_camera_upright(model: mujoco.MjModel, camera_id: int) -> None:
    """Roll the camera 180 degrees about its optical axis.

    Meta-World's corner2 is mounted upside down; mujoco-py (which DP3 used) returned images
    bottom row first, hiding that. Rolling about the optical axis gives the same set of rays
    (square image, symmetric pixel grid), so the point cloud is unchanged and images are upright.
    """
    roll = np.array([0.0, 0.0, 0.0, 1.0])  # 180 degrees about local z, (w, x, y, z)
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, model.cam_quat[camera_id], roll)
    model.cam_quat[camera_id] = quat


class MetaWorldTaskEnv(gym.Wrapper):
    """A Meta-World v3 task with seeded random placements, bool success and a step limit.

    Observation: the 39-D Meta-World state (goal observable), which is what the scripted experts
    read; `info["full_state"]` is the same vector and `info["success"]` a bool.
    """

    def __init__(
        self, env_id: str, max_episode_steps: int = MAX_EPISODE_STEPS, seed: int | None = None
    ):
        env = metaworld_env_classes()[env_id]()
        env._partially_observable = False  # goal position in the observation (experts need it)
        if "sawyer_observation_space" in env.__dict__:  # cached_property computed for the old value
            del env.sawyer_observation_space
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # Meta-World raises once its own 500-step horizon is passed; our limit is enforced here.
        env.max_path_length = max(env.max_path_length, max_episode_steps)
        camera_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        env.model.cam_pos[camera_id] = CAMERA_POS
        _flip_camera_upright(env.model, camera_id)
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), dtype=np.float64)
        self.env_id = env_id
        self.max_episode_steps = int(max_episode_steps)
        self._pending_seed = seed
        self._elapsed_steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        else:
            self._pending_seed = None
        if seed is not None:
            self.env.unwrapped.seed(int(seed))
        obs, info = self.env.reset()
        self._elapsed_steps = 0
        obs = np.asarray(obs, dtype=np.float64)
        info = dict(info, success=False, full_state=obs)
        return obs, info

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, reward, terminated, _truncated, info = self.env.step(action)
        self._elapsed_steps += 1
        obs = np.asarray(obs, dtype=np.float64)
        info = dict(info, success=bool(info.get("success", False)), full_state=obs)
        truncated = self._elapsed_steps >= self.max_episode_steps
        return obs, float(reward), bool(terminated), truncated, info


def metaworld_agent_pos(env: gym.Env) -> np.ndarray:
    """DP3's 9-D robot state: end-effector xyz, right finger-pad xyz, left finger-pad xyz."""
    sawyer = env.unwrapped
    return np.concatenate(
        [
            sawyer.get_endeff_pos(),
            sawyer._get_site_pos("rightEndEffector"),
            sawyer._get_site_pos("leftEndEffector"),
        ]
    ).astype(np.float32)


def metaworld_full_state(env: gym.Env, obs: Any) -> np.ndarray:
    """The 39-D Meta-World observation that the scripted expert reads."""
    return np.asarray(obs, dtype=np.float64)


class MetaWorldExpert:
    """A Meta-World scripted policy: `act(full_state) -> action (4,) float32` in [-1, 1]."""

    def __init__(self, env_id: str):
        self.env_id = env_id
        self.policy = metaworld_expert_classes()[env_id]()
        self.name = type(self.policy).__name__

    def act(self, full_state: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            # Meta-World warns when a proportional gain saturates; the env clips anyway.
            warnings.simplefilter("ignore", UserWarning)
            action = self.policy.get_action(np.asarray(full_state, dtype=np.float64))
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def __repr__(self) -> str:
        return f"MetaWorldExpert({self.name})"

"""The robot loop with a MuJoCo camera standing in for the robot's depth camera.

    python docs/examples/robot_loop.py policy.onnx --steps 50

Each step: render a depth frame, turn it into the policy's point cloud with `DepthToCloud`
(configured from the export's metadata), `OnnxPolicy.act`, send the action to the robot (here a
Meta-World arm). Only numpy, onnxruntime, fpsample and the simulator: no torch, and no
`fastdp.envs` (a robot computer has no simulation wrappers). On a real robot, replace `SimRobot`
with the camera's driver (uint16 depth, its intrinsics, the calibrated camera-to-world pose,
`convention="opencv"`) and the arm's controller.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from fastdp.deploy import OnnxPolicy
from fastdp.deploy.camera import DepthToCloud
from fastdp.geometry import Intrinsics

# Where DP3 (and fastdp's training data) mounts Meta-World's corner2 camera: a robot's camera
# is wherever it is bolted on, and its pose comes from calibration instead.
CAMERA_POS = (0.6, 0.295, 0.8)


class SimRobot:
    """A Meta-World arm and one MuJoCo depth camera, with the interface a real robot offers."""

    def __init__(self, task: str, camera: str, size: int, seed: int) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (osmesa also works)
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        name = task.removeprefix("metaworld/")
        env = ALL_V3_ENVIRONMENTS[f"{name}-v3"]()
        env._set_task_called = True  # a random placement per reset, as in training
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        env.seed(seed)
        self.env, self.model, self.data = env, env.model, env.data
        self.camera = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        env.model.cam_pos[self.camera] = CAMERA_POS
        self.renderer = mujoco.Renderer(env.model, height=size, width=size)
        self.renderer.enable_depth_rendering()
        self.intrinsics = Intrinsics.from_fovy(env.model.cam_fovy[self.camera], size, size)
        # MuJoCo's depth at the far clipping plane means "nothing there", like a 0 from a sensor
        self.max_depth = 0.99 * env.model.vis.map.zfar * env.model.stat.extent
        env.reset()

    def read_camera(self) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Depth (H, W) float metres and the camera pose (position, rotation), OpenGL frame."""
        self.renderer.update_scene(self.data, camera=self.camera)
        pose = (self.data.cam_xpos[self.camera], self.data.cam_xmat[self.camera].reshape(3, 3))
        return self.renderer.render(), pose

    def state(self) -> np.ndarray:
        """The 9-D agent_pos: end-effector xyz, right and left finger-pad xyz."""
        env = self.env
        sites = [env._get_site_pos("rightEndEffector"), env._get_site_pos("leftEndEffector")]
        return np.concatenate([env.get_endeff_pos(), *sites]).astype(np.float32)

    def send(self, action: np.ndarray) -> bool:
        """Apply one action; True once the task is solved."""
        _, _, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
        return bool(info.get("success", False))

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("onnx", help="a policy exported by `fastdp export` (Meta-World task)")
    parser.add_argument("--steps", type=int, default=100, help="control steps to run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--check", action="store_true", help="print the torch modules loaded")
    args = parser.parse_args()

    policy = OnnxPolicy(args.onnx, seed=args.seed)
    meta = policy.metadata
    robot = SimRobot(meta["task"], meta["cloud_camera"], int(meta["cloud_render_size"]), args.seed)
    to_cloud = DepthToCloud.from_metadata(
        meta,
        robot.intrinsics,
        convention=meta["cloud_convention"],  # the MuJoCo camera's frame, as in training
        max_depth=robot.max_depth,
        seed=args.seed,
    )
    policy.reset(seed=args.seed)
    solved = False
    for _ in range(args.steps):
        depth, pose = robot.read_camera()
        cloud = to_cloud(depth, pose)  # (num_points, 3) float32, world frame
        action = policy.act({"point_cloud": cloud, "agent_pos": robot.state()})
        solved = robot.send(action) or solved
    robot.close()
    print(f"ran {args.steps} steps, {policy.n_replans} chunks, solved: {solved}")
    if args.check:
        print("torch modules:", sorted(m for m in sys.modules if m.split(".")[0] == "torch"))


if __name__ == "__main__":
    main()

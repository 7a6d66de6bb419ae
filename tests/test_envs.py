"""Environments: registry, GL choice, back-projection, crop/FPS, wrappers, seeding."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fastdp.envs import (
    ActionChunkWrapper,
    PointCloudObservation,
    get_task,
    gl,
    list_tasks,
    make_env,
)
from fastdp.envs.make import make_expert
from fastdp.envs.pointcloud import crop_mask, sample_indices
from fastdp.errors import FastDPError

# -- registry -----------------------------------------------------------------------------------


def test_registry_has_all_50_metaworld_tasks_with_experts():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    specs = list_tasks("metaworld")
    assert len(specs) == 50
    assert {s.env_id for s in specs} == set(ALL_V3_ENVIRONMENTS)
    for spec in specs:
        assert spec.id == f"metaworld/{spec.env_id.removesuffix('-v3')}"
        assert spec.expert == ENV_POLICY_MAP[spec.env_id].__name__
        assert (spec.action_dim, spec.agent_pos_dim, spec.max_episode_steps) == (4, 9, 200)
    assert get_task("metaworld/peg-insert-side").expert == "SawyerPegInsertionSideV3Policy"


def test_unknown_task_lists_close_matches():
    with pytest.raises(
        FastDPError, match=r"unknown task 'metaworld/asembly'; did you mean: metaworld/assembly"
    ):
        get_task("metaworld/asembly")
    with pytest.raises(FastDPError, match="fastdp tasks"):
        get_task("zzzzzz")
    with pytest.raises(FastDPError, match="unknown suite"):
        list_tasks("robosuite")
    assert get_task("assembly-v3").id == "metaworld/assembly"


# -- GL -----------------------------------------------------------------------------------------


def test_gl_prefers_egl_then_osmesa_then_names_packages(monkeypatch):
    monkeypatch.setattr(gl.platform, "system", lambda: "Linux")
    monkeypatch.delitem(sys.modules, "mujoco")  # pretend mujoco is not imported yet
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    assert gl.configure_gl(can_load=lambda libs: True) == "egl"
    assert gl.os.environ["MUJOCO_GL"] == "egl"

    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("PYOPENGL_PLATFORM")
    assert gl.configure_gl(can_load=lambda libs: "libOSMesa.so" in libs) == "osmesa"

    monkeypatch.delenv("MUJOCO_GL")
    with pytest.raises(FastDPError, match="libegl1.*libosmesa6"):
        gl.configure_gl(can_load=lambda libs: False)

    monkeypatch.setenv("MUJOCO_GL", "glfw")  # an explicit choice is left alone
    assert gl.configure_gl(can_load=lambda libs: False) == "glfw"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="EGL/OSMesa are Linux backends")
def test_gl_is_chosen_at_the_first_render_even_after_mujoco_was_imported():
    # a fresh process without MUJOCO_GL or a display: mujoco is imported (choosing GLFW) before
    # fastdp.envs; importing sets nothing, and the first render still gets a headless context
    code = (
        "import json, os, mujoco, fastdp.envs\n"
        "assert 'MUJOCO_GL' not in os.environ\n"
        "env = fastdp.envs.make_env('metaworld/reach', num_points=64, render_size=32)\n"
        "obs, _ = env.reset(seed=0)\n"
        "frame = env.get_wrapper_attr('render_rgb')(32, 32)\n"
        "context = next(iter(env._renderers.values()))._gl_context\n"
        "print(json.dumps([os.environ['MUJOCO_GL'], type(context).__module__,"
        " obs['point_cloud'].shape, frame.shape, int(frame.max())]))\n"
        "env.close()\n"
    )
    env = {"PATH": "/usr/bin:/bin", "HOME": str(Path.home())}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    backend, module, cloud, frame, brightest = json.loads(out.stdout.strip().splitlines()[-1])
    assert backend in ("egl", "osmesa")
    assert module == f"mujoco.{backend}"
    assert (cloud, frame) == ([64, 3], [32, 32, 3])
    assert brightest > 0  # the scene was drawn, not an empty buffer


# -- back-projection against known geometry -----------------------------------------------------

SCENE = """
<mujoco>
  <visual><map znear="0.01" zfar="50"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <geom name="block" type="box" pos="0.2 0.1 0.15" size="0.1 0.1 0.15"/>
    <camera name="down" pos="0.2 0.1 1.5" fovy="60"/>
    <camera name="tilted" pos="0.8 -0.6 1.2" xyaxes="0.8 0.6 0 -0.3 0.4 0.866"/>
    <body name="ball" pos="0 0 3"><freejoint/><geom type="sphere" size="0.01"/></body>
  </worldbody>
</mujoco>
"""


class SceneEnv(gym.Env):
    """A real MuJoCo scene as a Gymnasium env (a far-away falling ball keeps it dynamic)."""

    def __init__(self):
        import mujoco  # after fastdp.envs, which picks the GL backend

        self.model = mujoco.MjModel.from_xml_string(SCENE)
        self.data = mujoco.MjData(self.model)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.model.nq,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        import mujoco

        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        return self.data.qpos.copy(), {}

    def step(self, action):
        import mujoco

        mujoco.mj_step(self.model, self.data)
        return self.data.qpos.copy(), 0.0, False, False, {"success": False}


def test_depth_of_a_plane_facing_the_camera_is_its_distance():
    env = PointCloudObservation(SceneEnv(), "down", num_points=256, render_size=64)
    env.reset(seed=0)
    depth = env.render_depth()
    # Pixels that see the floor (outside the block's footprint) are 1.5 m away along the axis.
    floor = depth > 1.4
    assert floor.mean() > 0.5
    np.testing.assert_allclose(depth[floor], 1.5, atol=2e-3)
    np.testing.assert_allclose(depth[~floor], 1.5 - 0.3, atol=2e-3)  # the block's top face
    env.close()


def test_back_projection_puts_points_on_the_known_surfaces():
    env = PointCloudObservation(SceneEnv(), "down", num_points=64 * 64, render_size=64)
    obs, _ = env.reset(seed=0)
    xyz = obs["point_cloud"]  # every pixel once
    on_floor = np.abs(xyz[:, 2]) < 2e-3
    on_top = np.abs(xyz[:, 2] - 0.3) < 2e-3
    assert np.all(on_floor | on_top)  # nothing else is visible from straight above
    top = xyz[on_top]
    assert np.all(np.abs(top[:, 0] - 0.2) <= 0.1 + 1e-3) and np.all(
        np.abs(top[:, 1] - 0.1) <= 0.1 + 1e-3
    )
    # fovy=60 at 1.5 m spans +-1.5 tan(30 deg); the outermost pixel centre is 63/64 of that.
    edge = 1.5 * np.tan(np.deg2rad(30)) * 63 / 64
    assert np.abs(xyz[on_floor, 0] - 0.2).max() == pytest.approx(edge, abs=1e-3)
    assert np.abs(xyz[on_floor, 1] - 0.1).max() == pytest.approx(edge, abs=1e-3)
    env.close()

    tilted = PointCloudObservation(
        SceneEnv(),
        "tilted",
        num_points=2000,
        render_size=64,
        crop=(np.array([-2.0, -2.0, -0.01]), np.array([2.0, 2.0, 0.01])),
    )
    obs, _ = tilted.reset(seed=0)
    np.testing.assert_allclose(
        obs["point_cloud"][:, 2], 0.0, atol=3e-3
    )  # the floor, seen at an angle
    tilted.close()


def test_rgb_points_and_image():
    env = PointCloudObservation(
        SceneEnv(), "down", num_points=100, render_size=32, use_rgb=True, image=True
    )
    obs, _ = env.reset(seed=0)
    assert obs["point_cloud"].shape == (100, 6) and obs["image"].shape == (32, 32, 3)
    assert obs["image"].dtype == np.uint8
    assert 0 <= obs["point_cloud"][:, 3:].min() and obs["point_cloud"][:, 3:].max() <= 255
    assert env.render_rgb(48, 40).shape == (40, 48, 3)
    env.close()


# -- crop and sampling ------------------------------------------------------------------------


def test_crop_mask_is_inclusive_box():
    points = np.array([[0, 0, 0], [1, 1, 1], [1.01, 0, 0], [-0.5, 0.5, -0.01]], np.float32)
    mask = crop_mask(points, np.array([-1, -1, 0.0]), np.array([1, 1, 1.0]))
    assert mask.tolist() == [True, True, False, False]


def test_sampling_counts_padding_and_fps_spread():
    rng = np.random.default_rng(0)
    cluster = rng.normal(0, 0.01, (1000, 3)).astype(np.float32)
    points = np.concatenate([cluster, [[5.0, 5.0, 5.0]]]).astype(np.float32)
    index = sample_indices(points, 64, "fps", rng)
    assert index.shape == (64,) and len(set(index.tolist())) == 64
    assert 1000 in sample_indices(points, 2, "fps", rng)  # FPS reaches the far point at once
    uniform = sample_indices(points, 64, "uniform", np.random.default_rng(1))
    assert len(set(uniform.tolist())) == 64
    few = sample_indices(points[:10], 25, "fps", rng)  # fewer points than asked: repeat them
    assert few.shape == (25,) and set(few.tolist()) == set(range(10))
    with pytest.raises(FastDPError, match="unknown sampler"):
        PointCloudObservation(SceneEnv(), "down", sampler="poisson")
    with pytest.raises(FastDPError, match="unknown camera 'nope'"):
        PointCloudObservation(SceneEnv(), "nope")


# -- Meta-World env -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def assembly_env():
    env = make_env("metaworld/assembly", num_points=128)
    yield env
    env.close()


def test_metaworld_env_passes_check_env_and_is_cropped(assembly_env):
    check_env(assembly_env, skip_render_check=True)
    obs, info = assembly_env.reset(seed=1)
    assert obs["point_cloud"].shape == (128, 3) and obs["point_cloud"].dtype == np.float32
    assert obs["agent_pos"].shape == (9,)
    assert assembly_env.observation_space.contains(obs)
    np.testing.assert_allclose(obs["agent_pos"][:3], info["full_state"][:3], atol=1e-5)
    assert info["full_state"].shape == (39,) and info["success"] is False
    low, high = assembly_env.crop
    assert np.all(obs["point_cloud"] >= low) and np.all(obs["point_cloud"] <= high)
    assert assembly_env.render_rgb(64, 48).shape == (48, 64, 3)


def test_same_seed_same_observations_new_seed_new_placement(assembly_env):
    other = make_env("metaworld/assembly", num_points=128)
    a, info_a = assembly_env.reset(seed=7)
    b, info_b = other.reset(seed=7)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(info_a["full_state"], info_b["full_state"])
    # Object/goal placement (full_state[36:39] is the goal) changes with every unseeded reset.
    _, info_c = assembly_env.reset()
    _, info_d = assembly_env.reset(seed=8)
    assert not np.allclose(info_a["full_state"][36:], info_c["full_state"][36:])
    assert not np.allclose(info_a["full_state"][36:], info_d["full_state"][36:])
    other.close()


def test_make_env_seed_applies_to_first_reset_and_episode_limit():
    env = make_env("metaworld/reach", obs="state", seed=3, max_episode_steps=5)
    first, _ = env.reset()
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    expert = make_expert("metaworld/reach")
    info = {"full_state": first}
    for step in range(5):
        _, _, terminated, truncated, info = env.step(expert.act(info["full_state"]))
        assert truncated == (step == 4) and not terminated
    with pytest.raises(FastDPError, match="unknown observation type"):
        make_env("metaworld/reach", obs="pixels")


# -- action chunks --------------------------------------------------------------------------------


class CountingEnv(gym.Env):
    """obs = number of steps taken; reward = the action; success at step 3; terminates at 5."""

    observation_space = gym.spaces.Box(0, 100, (1,), np.float32)
    action_space = gym.spaces.Box(-10, 10, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.actions = 0, []
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        self.actions.append(float(action[0]))
        obs = np.array([self.t], np.float32)
        return obs, float(action[0]), self.t >= 5, False, {"success": self.t == 3}


def test_chunk_wrapper_stacks_executes_and_stops():
    inner = CountingEnv()
    env = ActionChunkWrapper(inner, n_obs_steps=3, n_action_steps=2, max_episode_steps=100)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 1) and obs[:, 0].tolist() == [0, 0, 0]  # first obs repeated
    chunk = np.array([[1.0], [2.0], [3.0], [4.0]], np.float32)  # longer than n_action_steps
    obs, reward, terminated, truncated, info = env.step(chunk)
    assert inner.actions == [1.0, 2.0] and info["steps_executed"] == 2 and reward == 3.0
    assert obs[:, 0].tolist() == [0, 1, 2] and not info["success"]
    obs, reward, *_, info = env.step(np.array([[5.0], [6.0]], np.float32))
    assert info["success"] and obs[:, 0].tolist() == [2, 3, 4]  # success at step 3, not the last
    obs, reward, terminated, truncated, info = env.step(np.array([[7.0], [8.0]], np.float32))
    assert terminated and info["steps_executed"] == 1 and inner.actions[-1] == 7.0  # stopped at 5


def test_chunk_wrapper_truncates_at_max_episode_steps_and_passes_check_env():
    env = ActionChunkWrapper(CountingEnv(), n_obs_steps=2, n_action_steps=4, max_episode_steps=3)
    env.reset(seed=0)
    _, _, terminated, truncated, info = env.step(np.ones((4, 1), np.float32))
    assert truncated and not terminated and info["steps_executed"] == 3
    check_env(ActionChunkWrapper(CountingEnv(), 2, 4, 100), skip_render_check=True)


def test_chunk_wrapper_over_point_cloud_env_passes_check_env(assembly_env):
    env = ActionChunkWrapper(assembly_env, n_obs_steps=2, n_action_steps=3, max_episode_steps=200)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs["point_cloud"].shape == (2, 128, 3) and obs["agent_pos"].shape == (2, 9)
    np.testing.assert_array_equal(obs["point_cloud"][0], obs["point_cloud"][1])

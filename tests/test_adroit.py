"""Adroit tasks and `fastdp import minari`: state replay of a Minari dataset made here.

The Minari dataset is recorded with Minari's own DataCollector on AdroitHandDoor-v1 (random
actions; a wrapper puts `env.get_env_state()` into the info, as Minari's D4RL datasets have it).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics", reason="the adroit extra is not installed")

import gymnasium as gym  # noqa: E402
from helpers import run_cli  # noqa: E402

from fastdp.data import ReplayBuffer  # noqa: E402
from fastdp.envs import get_task, list_tasks, make_env  # noqa: E402
from fastdp.envs.adroit import ADROIT_TASKS, require_gymnasium_robotics  # noqa: E402
from fastdp.errors import FastDPError  # noqa: E402
from fastdp.sources.minari import import_minari  # noqa: E402

STEPS = 20  # per recorded episode
DOOR_ID = "test/door/random-v0"
NO_STATE_ID = "test/door/nostate-v0"
# DP3's agent_pos slices of qpos (its Adroit env's `qp[4:-2]`, `qp[2:-7]`, `qp[:-6]`, `qp[6:-6]`).
DP3_HAND_QPOS = {"door": (4, 28), "hammer": (2, 26), "pen": (0, 24), "relocate": (6, 30)}


class RecordState(gym.Wrapper):
    """Puts the simulator state into the info (as Minari's D4RL Adroit datasets have it).

    `start_state` (set before a reset) starts the episode from that state; `corrupt_from` makes
    the recorded qpos wrong from that step on (a recording that cannot be reproduced). With
    `record_state=False` only `success` is recorded (also at reset, as Minari needs the same
    info keys at every step).
    """

    start_state: dict | None = None
    corrupt_from: int | None = None

    def __init__(self, env: gym.Env, record_state: bool = True):
        super().__init__(env)
        self.record_state = record_state

    def _state(self) -> dict:
        if not self.record_state:
            return {}
        state = self.env.unwrapped.get_env_state()
        if self.corrupt_from is not None and self._t >= self.corrupt_from:
            state["qpos"] = state["qpos"] + 0.05
        return state

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.start_state is not None:
            self.env.unwrapped.set_env_state(self.start_state)
            obs = self.env.unwrapped._get_obs()
        self._t = 0
        return obs, dict(info, success=False, **self._state_info())

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        return obs, reward, terminated, truncated, dict(info, **self._state_info())

    def _state_info(self) -> dict:
        return {"state": self._state()} if self.record_state else {}


def _open_door_state() -> dict:
    env = gym.make("AdroitHandDoor-v1")
    env.reset(seed=1)
    state = env.unwrapped.get_env_state()
    hinge = env.unwrapped.door_hinge_addrs
    state["qpos"][hinge] = 1.5  # past the 1.35 rad success threshold
    env.close()
    return state


def _record(dataset_id: str, episodes: list[dict], record_state: bool = True) -> None:
    from minari import DataCollector

    wrapper = RecordState(gym.make("AdroitHandDoor-v1", max_episode_steps=STEPS), record_state)
    collector = DataCollector(wrapper, record_infos=True)
    rng = np.random.default_rng(0)
    for index, options in enumerate(episodes):
        wrapper.start_state = options.get("start_state")
        wrapper.corrupt_from = options.get("corrupt_from")
        collector.reset(seed=index)
        for _ in range(STEPS):
            action = np.clip(rng.normal(0.0, 0.5, 28), -1, 1).astype(np.float32)
            *_, terminated, truncated, _info = collector.step(action)
            if terminated or truncated:
                break
    with pytest.warns(UserWarning):  # Minari asks for a description and an eval env
        collector.create_dataset(dataset_id=dataset_id, algorithm_name="random", author="fastdp")
    collector.close()


@pytest.fixture(scope="module")
def minari_folder(tmp_path_factory):
    """A local Minari data folder with the test datasets; MINARI_DATASETS_PATH points at it."""
    pytest.importorskip("minari", reason="the adroit extra is not installed")
    pytest.importorskip("h5py", reason="Minari's hdf5 storage needs h5py (minari[hdf5])")
    pytest.importorskip("jax", reason="Minari's DataCollector needs jax (minari[create])")
    require_gymnasium_robotics()
    root = tmp_path_factory.mktemp("minari")
    patch = pytest.MonkeyPatch()
    patch.setenv("MINARI_DATASETS_PATH", str(root))
    # Episode 0: random, fails. 1: starts with the door open (succeeds). 2: its recorded states
    # drift from what happened (qpos off by 0.05 from step 5), so it cannot be restored.
    _record(DOOR_ID, [{}, {"start_state": _open_door_state()}, {"corrupt_from": 5}])
    _record(NO_STATE_ID, [{}], record_state=False)
    yield root
    patch.undo()


@pytest.fixture(scope="module")
def imported(minari_folder, tmp_path_factory):
    """The door dataset imported with every restorable episode kept."""
    out = tmp_path_factory.mktemp("out") / "door.zarr"
    result = import_minari(DOOR_ID, "adroit/door", out, only_success=False)
    return result, ReplayBuffer.open(out)


def _hand_geoms(model) -> np.ndarray:
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    hand = []
    for geom in range(model.ngeom):
        body = model.geom_bodyid[geom]
        while body > 0 and body != palm:
            body = model.body_parentid[body]
        if body == palm:
            hand.append(geom)
    return np.asarray(hand)


def _hit_geoms(env, points: np.ndarray) -> np.ndarray:
    """The geom that the camera ray through each point hits at that point (-1: none there)."""
    model, data = env.unwrapped.model, env.unwrapped.data
    camera = data.cam_xpos[env.get_wrapper_attr("camera_id")].copy()
    geom_id, hits = np.zeros(1, np.int32), []
    for point in points.astype(np.float64):
        ray = point - camera
        distance = np.linalg.norm(ray)
        hit = mujoco.mj_ray(model, data, camera, ray / distance, None, 1, -1, geom_id)
        hits.append(int(geom_id[0]) if hit >= 0 and abs(hit - distance) < 5e-3 else -1)
    return np.asarray(hits)


# -- tasks and envs ----------------------------------------------------------------------------


def test_task_specs_match_the_real_envs():
    require_gymnasium_robotics()
    assert [spec.id for spec in list_tasks("adroit")] == [
        "adroit/door",
        "adroit/hammer",
        "adroit/pen",
        "adroit/relocate",
    ]
    for name, task in ADROIT_TASKS.items():
        spec = get_task(f"adroit/{name}")
        assert (spec.env_id, spec.expert, spec.agent_pos_dim) == (
            task.env_id,
            "AdroitMPCExpert",
            24,
        )
        env = gym.make(task.env_id)
        env.reset(seed=0)
        sim = env.unwrapped
        assert env.action_space.shape == (spec.action_dim,)
        assert list(sim._state_space.spaces) == sorted(key for key, _ in task.state_layout)
        state = sim.get_env_state()
        assert {key: np.size(state[key]) for key, _ in task.state_layout} == dict(task.state_layout)
        # agent_pos is DP3's slice of qpos: the 24 hand joints.
        from fastdp.envs.adroit import adroit_agent_pos

        start, stop = DP3_HAND_QPOS[name]
        np.testing.assert_array_equal(
            adroit_agent_pos(env), sim.data.qpos[start:stop].astype(np.float32)
        )
        env.close()
    assert get_task("adroit/pen").max_episode_steps == 100  # as D4RL's pen datasets
    assert [ADROIT_TASKS[n].action_dim for n in ("door", "hammer", "pen")] == [28, 26, 24]


def test_pointcloud_env_spaces_seed_and_full_state():
    from gymnasium.utils.env_checker import check_env

    env = make_env("adroit/hammer", seed=3)
    # The close check re-makes the env from its gym registration, which fastdp's wrappers lack.
    with pytest.warns(UserWarning):  # "a Box observation space maximum value is infinity"
        check_env(env, skip_render_check=True, skip_close_check=True)
    env.close()
    env = make_env("adroit/hammer", seed=3)
    obs, info = env.reset()
    assert env.observation_space.contains(obs)
    assert obs["point_cloud"].shape == (512, 3) and obs["agent_pos"].shape == (24,)
    assert info["success"] is False and info["full_state"].shape == (69,)
    low, high = ADROIT_TASKS["hammer"].crop_low, ADROIT_TASKS["hammer"].crop_high
    assert np.all(obs["point_cloud"] >= low) and np.all(obs["point_cloud"] <= high)
    action = np.full(26, 0.3, np.float32)
    obs1, _, _, _, info1 = env.step(action)
    assert isinstance(info1["success"], bool)

    # Same seed, same observations; restoring full_state in another env gives the same cloud.
    again = make_env("adroit/hammer", seed=3)
    np.testing.assert_array_equal(again.reset()[0]["point_cloud"], obs["point_cloud"])
    again.get_wrapper_attr("restore")(info1["full_state"])
    np.testing.assert_array_equal(again.get_wrapper_attr("point_cloud")(), obs1["point_cloud"])
    env.close()
    again.close()


def test_manipulation_view_moves_the_fixed_camera_of_that_env_only():
    from fastdp.envs.adroit import CameraView, place_camera
    from fastdp.envs.make import cloud_settings

    moved = make_env("adroit/hammer", seed=0)  # default: the "manipulation" view
    model_view = make_env("adroit/hammer", camera="fixed", seed=0)
    assert moved.get_wrapper_attr("camera") == "manipulation"
    fixed = mujoco.mj_name2id(moved.unwrapped.model, mujoco.mjtObj.mjOBJ_CAMERA, "fixed")
    assert moved.get_wrapper_attr("camera_id") == fixed
    view = ADROIT_TASKS["hammer"].view
    # the camera sits `distance` from `lookat` and looks at it (its -z axis)
    pos = moved.unwrapped.data.cam_xpos[fixed]
    axis = -moved.unwrapped.data.cam_xmat[fixed].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(np.linalg.norm(pos - view.lookat), view.distance, atol=1e-9)
    np.testing.assert_allclose(pos + view.distance * axis, view.lookat, atol=1e-9)
    # the other env's model is untouched, so its cloud differs
    assert not np.allclose(model_view.unwrapped.data.cam_xpos[fixed], pos)
    a, b = moved.reset(seed=0)[0], model_view.reset(seed=0)[0]
    assert not np.array_equal(a["point_cloud"], b["point_cloud"])
    assert cloud_settings("adroit/hammer")["camera_view"] == {
        "lookat": view.lookat, "distance": view.distance, "azimuth": view.azimuth,
        "elevation": view.elevation}  # fmt: skip
    assert "camera_view" not in cloud_settings("adroit/hammer", "fixed")
    # elevation -90 looks straight down
    place_camera(model_view.unwrapped.model, fixed, CameraView((0.0, 0.0, 0.0), 1.0, 90.0, -90.0))
    mujoco.mj_forward(model_view.unwrapped.model, model_view.unwrapped.data)
    np.testing.assert_allclose(model_view.unwrapped.data.cam_xpos[fixed], [0, 0, 1], atol=1e-9)
    with pytest.raises(FastDPError, match="no 'manipulation' camera"):
        make_env("adroit/pen", camera="manipulation")
    for env in (moved, model_view):
        env.close()


# -- import by state replay --------------------------------------------------------------------


def test_import_writes_dp3_layout_with_provenance(imported):
    result, buffer = imported
    assert (result.n_read, result.n_kept, result.n_steps) == (3, 2, 2 * STEPS)
    assert [o.source_id for o in result.unrestorable] == [2]
    assert "step 5" in result.unrestorable[0].reason and "differs" in result.unrestorable[0].reason
    assert buffer.zarr_format == 2
    assert buffer.n_episodes == 2 and list(buffer.episode_lengths) == [STEPS, STEPS]
    shapes = {key: buffer[key].shape for key in buffer.keys()}
    assert shapes == {
        "point_cloud": (2 * STEPS, 512, 3),
        "state": (2 * STEPS, 24),
        "action": (2 * STEPS, 28),
        "full_state": (2 * STEPS, 63),
    }
    attrs = buffer.attrs
    assert attrs["task"] == "adroit/door" and attrs["source_dataset"] == DOOR_ID
    assert attrs["env_id"] == "AdroitHandDoor-v1" and attrs["camera"] == "manipulation"
    assert attrs["source_episodes"] == [0, 1] and attrs["skipped_unrestorable"] == [2]


def test_replayed_states_reproduce_the_recorded_observations(imported):
    import minari

    _, buffer = imported
    recording = minari.load_dataset(DOOR_ID)
    env = make_env("adroit/door", obs="state")
    env.reset(seed=0)
    joint_obs = list(ADROIT_TASKS["door"].joint_obs)
    for index in (0, 1):
        source = recording[index]
        stored = buffer.get_episode(index)
        np.testing.assert_array_equal(stored["action"], source.actions)
        hand_qpos = source.infos["state"]["qpos"][:STEPS, 4:28]
        np.testing.assert_array_equal(stored["state"], hand_qpos.astype(np.float32))
        for t in range(STEPS):
            env.restore(stored["full_state"][t])
            observed, recorded = env.state_observation(), source.observations[t]
            # Joint angles exactly; at the first step everything (it comes from reset).
            assert np.max(np.abs(observed[joint_obs] - recorded[joint_obs])) < 1e-9
            if t == 0:
                assert np.max(np.abs(observed - recorded)) < 1e-9
            # Later site positions in a recording lag one 2 ms physics substep: close, not equal.
            assert np.max(np.abs(observed - recorded)) < 0.02
    env.close()


def test_point_clouds_see_the_hand_and_the_door(imported):
    _, buffer = imported
    env = make_env("adroit/door")
    env.reset(seed=0)
    model = env.unwrapped.model
    hand = _hand_geoms(model)
    door_bodies = {
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("frame", "door", "latch")
    }
    for step in (0, STEPS - 1, STEPS + 10):
        env.get_wrapper_attr("restore")(buffer["full_state"][step])
        cloud = buffer["point_cloud"][step]
        # What the env renders from the stored state is what was stored.
        np.testing.assert_array_equal(env.get_wrapper_attr("point_cloud")(), cloud)
        hits = _hit_geoms(env, cloud)
        on_hand = np.isin(hits, hand).sum()
        on_door = sum(model.geom_bodyid[g] in door_bodies for g in hits if g >= 0)
        assert on_hand >= 25, f"step {step}: only {on_hand} of 512 points on the hand"
        assert on_door >= 100, f"step {step}: only {on_door} of 512 points on the door"
        assert (hits >= 0).mean() > 0.9  # nearly every point lies on a surface of the scene
    env.close()


def test_only_success_keeps_the_successful_episode(minari_folder, tmp_path):
    result = import_minari(DOOR_ID, "adroit/door", tmp_path / "ok.zarr", episodes=1)
    assert (result.n_read, result.n_failed, result.n_kept) == (2, 1, 1)
    buffer = ReplayBuffer.open(tmp_path / "ok.zarr")
    assert buffer.attrs["source_episodes"] == [1] and buffer.n_steps == STEPS


# -- bad input: one line, exit code 2 ----------------------------------------------------------


@pytest.mark.parametrize(
    ("source", "task", "message"),
    [
        ("D4RL/door/expert-v2", "adroit/door", "`minari download D4RL/door/expert-v2`"),
        (DOOR_ID, "adroit/hammer", "recorded on AdroitHandDoor-v1, not on AdroitHandHammer-v1"),
        (NO_STATE_ID, "adroit/door", "has no recorded simulator states"),
    ],
    ids=["not-present", "other-env", "no-states"],
)
def test_bad_input_is_one_line_and_exit_2(
    minari_folder, tmp_path, monkeypatch, capsys, source, task, message
):
    out = tmp_path / "out.zarr"
    code, _, err = run_cli(
        monkeypatch, capsys, "import", "minari", source, "--task", task, "--out", str(out)
    )
    assert code == 2
    assert message in err and err.startswith("error:")
    assert err.strip().count("\n") == 0
    assert not out.exists()


def test_cli_import_reports_skipped_episodes(minari_folder, tmp_path):
    from typer.testing import CliRunner

    from fastdp.cli.main import app

    out = tmp_path / "cli.zarr"
    args = ["import", "minari", DOOR_ID, "--task", "adroit/door", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--keep-failures", "--num-points", "256"])
    assert result.exit_code == 0, result.output
    output = " ".join(result.output.split())  # undo rich's line wrapping
    assert "skipped source episode 2: cannot be restored (step 5:" in output
    assert "2 episodes, 40 steps" in output and "1 unrestorable skipped" in output
    assert ReplayBuffer.open(out)["point_cloud"].shape == (40, 256, 3)
    with pytest.raises(FastDPError, match="already exists"):  # main() turns it into exit 2
        CliRunner().invoke(app, args, catch_exceptions=False)


# -- DP3's own Adroit files --------------------------------------------------------------------


def _write_dp3_adroit_file(path, action_dim: int, episode_lengths=(120, 110)) -> None:
    """A zarr in DP3's Adroit layout, written as DP3 writes it (format 2, Blosc zstd)."""
    import numcodecs
    import zarr

    rng = np.random.default_rng(0)
    steps = sum(episode_lengths)
    compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    arrays = {
        "img": rng.integers(0, 255, (steps, 84, 84, 3), dtype=np.uint8),
        "depth": rng.random((steps, 84, 84), dtype=np.float32),
        "point_cloud": rng.normal(size=(steps, 512, 6)).astype(np.float32),
        "state": rng.normal(size=(steps, 24)).astype(np.float32),
        "action": rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32),
    }
    for key, value in arrays.items():
        chunks = (100, *value.shape[1:])
        data.create_array(key, data=value, chunks=chunks, compressors=compressor)
    meta.create_array("episode_ends", data=np.cumsum(episode_lengths).astype(np.int64))


@pytest.mark.parametrize(("task", "action_dim"), [("adroit/hammer", 26), ("adroit/pen", 24)])
def test_dp3_adroit_file_loads_and_fits_the_env(tmp_path, task, action_dim):
    from fastdp.data.dataset import PointCloudDataset
    from fastdp.rollout.evaluate import check_env_fits

    path = tmp_path / "adroit_dp3_expert.zarr"
    _write_dp3_adroit_file(path, action_dim)
    dataset = PointCloudDataset(path, n_obs_steps=2, horizon=8)
    assert dataset.shapes == {"point_cloud": (512, 3), "agent_pos": (24,), "action": (action_dim,)}
    item = dataset[0]
    assert item["obs"]["point_cloud"].shape == (2, 512, 3) and item["action"].shape == (
        8,
        action_dim,
    )

    env = make_env(task)
    assert env.observation_space["point_cloud"].shape == dataset.shapes["point_cloud"]
    assert env.observation_space["agent_pos"].shape == dataset.shapes["agent_pos"]
    assert env.action_space.shape == dataset.shapes["action"]
    env.close()
    shapes = {"action_dim": action_dim, "agent_pos_dim": 24, "num_points": 512, "point_dim": 3}
    check_env_fits(shapes, task)
    with pytest.raises(FastDPError, match="action_dim"):
        check_env_fits(shapes, "adroit/door")  # 28-D actions there


def test_a_policy_trains_on_door_data_and_evaluates_on_the_door(tmp_path, monkeypatch, capsys):
    """The chain a user runs on Adroit data: train on a door-shaped dataset (28-D actions, 24-D
    hand state, 512-point clouds rendered by the `manipulation` camera), then evaluate it closed
    loop in AdroitHandDoor-v1 with the camera the data names."""
    import json

    from fastdp.training import TrainConfig, train

    rng = np.random.default_rng(0)
    buffer = ReplayBuffer.create(
        tmp_path / "door.zarr", attrs={"task": "adroit/door", "camera": "manipulation"}
    )
    for _ in range(2):
        buffer.append_episode({
            "point_cloud": rng.normal(size=(12, 512, 3)).astype(np.float32),
            "state": rng.normal(size=(12, 24)).astype(np.float32),
            "action": rng.uniform(-1, 1, (12, 28)).astype(np.float32),
        })  # fmt: skip
    tiny = {"n_layers": 1, "hidden_dim": 32, "diffusion_step_embed_dim": 32,
            "encoder_channels": [16, 32], "encoder_out_dim": 16, "state_mlp_dims": [16],
            "d_state": 4, "num_inference_steps": 2, "warmup_steps": 1}  # fmt: skip
    config = TrainConfig(epochs=1, batch_size=8, lr_warmup_steps=1, device="cpu", threads=1)
    train(tmp_path / "door.zarr", tmp_path / "run", tiny, config, progress=False)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["task"] == "adroit/door" and saved["camera"] == "manipulation"
    assert saved["policy"]["action_dim"] == 28 and saved["policy"]["agent_pos_dim"] == 24

    code, out, err = run_cli(monkeypatch, capsys, "eval", tmp_path / "run", "--episodes", 1,
                             "--steps", 6, "--out", tmp_path / "eval")  # fmt: skip
    assert code == 0, err
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert results["task"] == "adroit/door" and results["per_episode"][0]["steps"] == 6
    assert results["per_episode"][0]["error"] is None

"""The MPC planner (`fastdp.envs.mpc`) and the Adroit expert of `fastdp collect adroit/*`."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from helpers import run_cli

from fastdp.envs.mpc import MPCConfig, MPCPlanner
from fastdp.errors import FastDPError

# A 1-DoF slide with a motor: the optimum is the cart at rest at x = 0.3.
SLIDE_XML = """
<mujoco>
  <option timestep="0.02"/>
  <worldbody>
    <body name="cart">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <geom type="box" size="0.05 0.05 0.05" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="x" gear="1" ctrlrange="-1 1"/></actuator>
</mujoco>
"""
TARGET = 0.3


def slide_cost(states: np.ndarray) -> np.ndarray:
    x, v = states[..., 1], states[..., 2]  # FULLPHYSICS: time, qpos, qvel
    return np.mean((x - TARGET) ** 2 + 0.1 * v**2, axis=-1)


def slide_planner(seed: int = 0, **settings) -> tuple[MPCPlanner, mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(SLIDE_XML)
    data = mujoco.MjData(model)
    config = MPCConfig(samples=16, horizon=20, knots=4, noise_std=0.5).with_overrides(settings)
    planner = MPCPlanner(model, [0.0], [1.0], 2, slide_cost, config)
    planner.reset(np.zeros(1), seed=seed)
    return planner, model, data


def run_slide(planner, model, data, steps: int) -> list[float]:
    actions = []
    for _ in range(steps):
        action = planner.step(planner.physics_state(data))
        data.ctrl[:] = action
        mujoco.mj_step(model, data, nstep=2)
        actions.append(float(action[0]))
    return actions


def test_grasp_costs_want_the_palm_over_the_object_and_the_hand_open_until_there():
    from fastdp.envs.adroit_costs import FLEXION_JOINTS, _grasp, _reach_from_above

    ball = np.array([[0.0, 0.0, 0.03]])
    above = np.array([[0.0, 0.0, 0.11]])  # 8 cm over the ball
    beside = np.array([[0.08, 0.0, 0.03]])  # 8 cm beside it, at table height
    assert _reach_from_above(above, ball)[0] < _reach_from_above(beside, ball)[0]
    # over the ball the target comes down to the ball itself
    np.testing.assert_allclose(_reach_from_above(ball, ball), [0.0])

    def hand(bent: float) -> dict:
        return {j: np.array([bent]) for j in FLEXION_JOINTS}

    far, near = np.array([0.2]), np.array([0.03])
    assert _grasp(hand(0.0), far)[0] < _grasp(hand(1.0), far)[0]  # open on the way
    assert _grasp(hand(1.0), near)[0] < _grasp(hand(0.0), near)[0]  # closed at the object


def test_hold_radius_counts_the_swing_only_with_the_hand_on_the_handle():
    from fastdp.envs.adroit_costs import FLEXION_JOINTS, NAIL_OUT, hammer_cost

    def state(palm_to_handle: float, head_to_nail: float) -> dict:
        handle = np.array([[0.0, -0.2, 0.1]])
        return {
            "S_grasp": handle + [[0.0, 0.0, palm_to_handle]],
            "Object": handle,
            "tool": np.array([[0.3, 0.0, 0.2]]) + [[head_to_nail, 0.0, 0.0]],
            "S_target": np.array([[0.3, 0.0, 0.2]]),
            "nail_goal": np.array([[0.3, 0.0, 0.2 - NAIL_OUT]]),
            "qvel": np.zeros((1, 3)),
            **{j: np.array([0.5]) for j in FLEXION_JOINTS},
        }

    hooked_near, hooked_far = state(0.07, 0.05), state(0.07, 0.3)
    held_near, held_far = state(0.02, 0.05), state(0.02, 0.3)
    # the default cost pays for the head coming to the nail however the hammer moves
    assert hammer_cost(hooked_near)[0] < hammer_cost(hooked_far)[0]
    # with hold_radius, only with the palm on the handle
    assert hammer_cost(hooked_near, 0.05)[0] == hammer_cost(hooked_far, 0.05)[0]
    assert hammer_cost(held_near, 0.05)[0] < hammer_cost(held_far, 0.05)[0]
    assert hammer_cost(held_near, 0.05)[0] < hammer_cost(hooked_near, 0.05)[0]
    np.testing.assert_allclose(hammer_cost(held_far, 0.05), hammer_cost(held_far))


@pytest.mark.parametrize("temperature", [0.1, 0.0])  # MPPI and best-of
def test_planner_drives_a_slide_to_its_optimum(temperature):
    planner, model, data = slide_planner(temperature=temperature)
    start = planner.physics_state(data)
    # searches from one state lower the nominal plan's cost (candidate 0 is the nominal)
    nominal = [planner.search(start)[0] for _ in range(8)]
    assert nominal[-1] < 0.7 * nominal[0]
    planner.reset(np.zeros(1), seed=0)
    run_slide(planner, model, data, 150)
    assert abs(data.qpos[0] - TARGET) < 0.03 and abs(data.qvel[0]) < 0.1


def test_smoothness_makes_the_executed_actions_change_less():
    rough = run_slide(*slide_planner(), 150)
    planner, model, data = slide_planner(smoothness=1.0)
    smooth = run_slide(planner, model, data, 150)
    assert abs(data.qpos[0] - TARGET) < 0.03  # still reaches the optimum
    change = [np.mean(np.diff(a) ** 2) for a in (rough, smooth)]
    assert change[1] < 0.5 * change[0]


def test_rollout_states_are_those_of_mj_step():
    planner, model, data = slide_planner()
    plans = np.full((1, planner.config.horizon, 1), 0.7)
    states = planner.rollout(planner.physics_state(data), plans)
    data.ctrl[:] = 0.7
    mujoco.mj_step(model, data, nstep=2 * 3)  # three env steps of frame skip 2
    np.testing.assert_allclose(states[0, 2, 1:3], [data.qpos[0], data.qvel[0]], atol=1e-12)


def test_same_seed_same_actions_other_seed_others():
    first = run_slide(*slide_planner(seed=3), 10)
    assert run_slide(*slide_planner(seed=3), 10) == first
    assert run_slide(*slide_planner(seed=4), 10) != first
    assert run_slide(*slide_planner(seed=3, threads=2), 10) == first  # threads change nothing


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"samples": "1"}, "samples must be at least 2"),
        ({"horizon": "0"}, "horizon must be at least 1"),
        ({"knots": "9", "horizon": "4"}, "knots (9) cannot exceed the horizon (4)"),
        ({"threads": "8"}, "threads must be at most 2"),
        ({"noise_std": "-1"}, "noise_std must be in (0, 2]"),
        ({"temperature": "-0.5"}, "temperature must be >= 0"),
        ({"smoothness": "-1"}, "smoothness must be >= 0"),
        ({"hold_radius": "2"}, "hold_radius must be in [0, 1] m"),
        ({"restarts": "-1"}, "restarts must be 0 to 20, got -1"),
        ({"horizon": "ten"}, "horizon must be an integer, got 'ten'"),
        ({"sampels": "8"}, "unknown expert setting 'sampels'"),
    ],
)
def test_impossible_settings_are_one_clear_error(settings, message):
    with pytest.raises(FastDPError) as error:
        MPCConfig().with_overrides(settings)
    assert message in str(error.value)


# -- the Adroit expert ---------------------------------------------------------------------------

adroit = pytest.importorskip("fastdp.envs.adroit")


@pytest.fixture(scope="module")
def door_env():
    pytest.importorskip("gymnasium_robotics", reason="the adroit extra is not installed")
    env = adroit.AdroitTaskEnv(adroit.adroit_task("door"), max_episode_steps=200)
    yield env
    env.close()


def door_expert(**settings):
    from fastdp.envs.make import make_expert

    return make_expert("adroit/door", settings)


def _palm_to_handle(sim) -> float:
    return float(
        np.linalg.norm(
            sim.data.site_xpos[sim.grasp_site_id] - sim.data.site_xpos[sim.handle_site_id]
        )
    )


def test_door_expert_turns_the_latch_and_moves_the_door(door_env):
    expert = door_expert(samples=12, horizon=10, replan_every=2)  # a test-sized budget
    _, info = door_env.reset(seed=2)
    expert.reset(2)
    sim = door_env.unwrapped
    latch = sim.model.jnt_qposadr[mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_JOINT, "latch")]
    hinge = sim.door_hinge_addrs
    start = _palm_to_handle(sim)
    for _ in range(70):
        _, _, _, _, info = door_env.step(expert.act(info["full_state"]))
    expert.close()
    assert sim.data.qpos[latch] > 1.0  # the handle is turned
    # the door leaves its closed position (0 rad); it swings open later in full episodes
    assert sim.data.qpos[hinge] > 0.005
    assert _palm_to_handle(sim) < 0.5 * start


def test_door_expert_same_seed_same_actions(door_env):
    runs = []
    for seed in (5, 5, 6):
        expert = door_expert(samples=4, horizon=4, knots=2)
        _, info = door_env.reset(seed=1)
        expert.reset(seed)
        actions = []
        for _ in range(4):
            actions.append(expert.act(info["full_state"]))
            _, _, _, _, info = door_env.step(actions[-1])
        expert.close()
        runs.append(np.stack(actions))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_hammer_expert_takes_the_handle_by_default_and_zero_turns_it_off():
    from fastdp.envs.adroit_expert import expert_config

    assert expert_config("adroit/hammer").hold_radius == 0.05
    assert expert_config("adroit/hammer", {"hold_radius": "0"}).hold_radius == 0.0
    for task in ("adroit/door", "adroit/pen", "adroit/relocate"):
        assert expert_config(task).hold_radius == 0.0


def _first_success(env, expert, seed: int) -> int | None:
    """Env steps up to and with the first success of the expert's episode, or None."""
    _, info = env.reset(seed=seed)
    expert.reset(seed)
    for step in range(1, 101):
        _, _, _, _, info = env.step(expert.act(info["full_state"]))
        if info["success"]:
            return step
    return None


def test_pen_expert_restarts_play_a_stream_that_succeeded_privately():
    """Env seed 2613022947 (collect's attempt 3 at seed 0) with a test-sized planner: its first
    noise stream loses the pen, its second turns it to the goal in 21 steps."""
    from fastdp.envs.adroit_expert import expert_config
    from fastdp.envs.make import make_env, make_expert

    pytest.importorskip("gymnasium_robotics", reason="the adroit extra is not installed")
    for task in ("door", "hammer", "pen", "relocate"):
        assert expert_config(f"adroit/{task}").restarts == 0  # off unless asked for
    env = make_env("adroit/pen", num_points=64)  # a point-cloud env, as collect records in
    tiny, seed = {"samples": 8, "horizon": 6, "knots": 2}, 2613022947
    plain = make_expert("adroit/pen", tiny)
    assert _first_success(env, plain, seed) is None and plain.search_log == []
    expert = make_expert("adroit/pen", {**tiny, "restarts": 3})
    first = _first_success(env, expert, seed)
    assert expert.search_log == [
        {"restart": 0, "success_step": None},  # the stream the plain expert played
        {"restart": 1, "success_step": first},  # the live episode repeats it step for step
    ]
    assert first is not None and len(expert.search_seconds) == 1
    for each in (plain, expert, env):
        each.close()


def test_collect_adroit_door_writes_a_dataset(tmp_path, monkeypatch, capsys, door_env):
    from fastdp.data import ReplayBuffer

    out = tmp_path / "door.zarr"
    args = ["collect", "adroit/door", "-n", "1", "--out", out, "--max-episode-steps", "6"]
    args += ["--keep-failures", "--workers", "1", "--seed", "3"]
    args += ["--expert-config", "samples=4", "--expert-config", "horizon=3"]
    code, stdout, err = run_cli(monkeypatch, capsys, *args)
    assert code == 0, err
    assert "saved 1 episodes" in stdout
    buffer = ReplayBuffer.open(out)
    episode = buffer.get_episode(0)
    assert episode["point_cloud"].shape == (6, 512, 3) and episode["state"].shape == (6, 24)
    assert episode["action"].shape == (6, 28) and episode["full_state"].shape == (6, 63)
    assert np.all(np.abs(episode["action"]) <= 1.0)
    attrs = buffer.attrs
    assert attrs["expert"] == "AdroitMPCExpert" and attrs["camera"] == "manipulation"
    assert attrs["expert_config"]["samples"] == 4 and attrs["expert_config"]["horizon"] == 3
    assert attrs["episode_success"] == [False] and len(attrs["episode_seeds"]) == 1
    # resuming with other planner settings would mix two experts in one dataset
    args[3] = "2"
    code, _, err = run_cli(monkeypatch, capsys, *args[:-1], "horizon=4", "--resume")
    assert code == 2 and "expert_config" in err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["adroit/door", "--expert-config", "samples=1"], "samples must be at least 2"),
        (["adroit/door", "--expert-config", "horizon"], "--expert-config takes KEY=VALUE"),
        (["adroit/dor"], "unknown task 'adroit/dor'"),
        (["metaworld/assembly", "--expert-config", "samples=8"], "takes no expert settings"),
        (["adroit/door", "--expert-config", "hold_radius=0.05"], "applies to hammer only"),
    ],
)
def test_collect_bad_input_one_line_exit_2(tmp_path, monkeypatch, capsys, extra, message):
    out = tmp_path / "bad.zarr"
    code, _, err = run_cli(monkeypatch, capsys, "collect", *extra, "--out", out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_collect_help_names_every_expert_setting(monkeypatch, capsys):
    import dataclasses

    monkeypatch.setenv("COLUMNS", "200")  # no setting name cut by the help's line wrapping
    code, out, _ = run_cli(monkeypatch, capsys, "collect", "--help")
    assert code == 0
    for field in dataclasses.fields(MPCConfig):
        assert field.name in out


def test_tasks_names_the_adroit_expert(monkeypatch, capsys):
    code, stdout, _ = run_cli(monkeypatch, capsys, "tasks", "--suite", "adroit")
    assert code == 0 and stdout.count("AdroitMPCExpert") == 4

"""`fastdp collect` end to end: real Meta-World expert, real zarr, through the CLI entry point."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from fastdp.data import ReplayBuffer

KEYS = ["action", "full_state", "point_cloud", "state"]


def short(out, *extra) -> list[str]:
    """A quick collection: 12-step episodes of reach, kept even though the expert has no time."""
    return [
        "collect",
        "metaworld/reach",
        "--out",
        str(out),
        "--num-points",
        "64",
        "--max-episode-steps",
        "12",
        "--keep-failures",
        *extra,
    ]


def arrays(path) -> dict[str, np.ndarray]:
    buffer = ReplayBuffer.open(path)
    return {key: buffer[key] for key in buffer.keys()} | {"episode_ends": buffer.episode_ends}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    np.testing.assert_array_equal(a["episode_ends"], b["episode_ends"], err_msg="episode_ends")
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_collect_keeps_successful_expert_episodes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "assembly.zarr"
    code, _, err = run_cli(
        monkeypatch,
        capsys,
        "collect",
        "metaworld/assembly",
        "--episodes",
        "1",
        "--out",
        out,
        "--max-episode-steps",
        "110",
        "--seed",
        "1",
    )
    assert code == 0
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 1 and buffer.n_steps == 110  # full length, not cut at success
    assert sorted(buffer.keys()) == KEYS
    episode = buffer.get_episode(0)
    assert episode["point_cloud"].shape == (110, 512, 3) and episode["state"].shape == (110, 9)
    assert episode["full_state"].shape == (110, 39) and episode["action"].shape == (110, 4)
    attrs = buffer.attrs
    assert attrs["task"] == "metaworld/assembly" and attrs["expert"] == "SawyerAssemblyV3Policy"
    assert attrs["episode_success"] == [True] and attrs["num_points"] == 512
    assert attrs["camera"] == "corner2" and len(attrs["episode_seeds"]) == 1
    assert attrs["fastdp_version"]


def test_image_option_stores_camera_frames(tmp_path, monkeypatch, capsys):
    out = tmp_path / "img.zarr"
    assert run_cli(monkeypatch, capsys, *short(out, "--episodes", "1", "--image"))[0] == 0
    img = ReplayBuffer.open(out)["img"]
    assert img.shape == (12, 128, 128, 3) and img.dtype == np.uint8 and img.std() > 10


def test_attempt_bound_stops_with_a_clear_message(tmp_path, monkeypatch, capsys):
    out = tmp_path / "fail.zarr"
    # 12 steps are far too few for the expert to reach: every attempt fails.
    code, _, err = run_cli(
        monkeypatch,
        capsys,
        "collect",
        "metaworld/assembly",
        "--episodes",
        "1",
        "--out",
        out,
        "--num-points",
        "32",
        "--max-episode-steps",
        "12",
        "--max-attempts",
        "2",
    )
    assert code == 2
    assert "only 0 of 1 episodes succeeded within 2 attempts" in err
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 0 and buffer.attrs["next_attempt"] == 2


def test_same_seed_bit_identical_any_workers_and_resume(tmp_path, monkeypatch, capsys):
    a_args = short(tmp_path / "a.zarr", "--episodes", "3", "--seed", "5")
    assert run_cli(monkeypatch, capsys, *a_args)[0] == 0
    b_args = short(tmp_path / "b.zarr", "--episodes", "3", "--seed", "5", "--workers", "2")
    assert run_cli(monkeypatch, capsys, *b_args)[0] == 0
    a = arrays(tmp_path / "a.zarr")
    assert a["episode_ends"].tolist() == [12, 24, 36]
    assert_same(a, arrays(tmp_path / "b.zarr"))
    # Episodes differ from each other (new placement per attempt) and from another seed.
    assert not np.array_equal(a["full_state"][0], a["full_state"][12])
    c_args = short(tmp_path / "c.zarr", "--episodes", "1", "--seed", "6")
    assert run_cli(monkeypatch, capsys, *c_args)[0] == 0
    assert not np.array_equal(a["full_state"][0], arrays(tmp_path / "c.zarr")["full_state"][0])
    # Collect 1, then resume to 3: the same dataset as collecting 3 at once.
    d = tmp_path / "d.zarr"
    assert run_cli(monkeypatch, capsys, *short(d, "--episodes", "1", "--seed", "5"))[0] == 0
    assert (
        run_cli(monkeypatch, capsys, *short(d, "--episodes", "3", "--seed", "5", "--resume"))[0]
        == 0
    )
    assert_same(a, arrays(d))
    assert (
        ReplayBuffer.open(d).attrs["episode_seeds"]
        == ReplayBuffer.open(tmp_path / "a.zarr").attrs["episode_seeds"]
    )


def test_action_noise_perturbs_the_episode_and_records_the_experts_actions(
    tmp_path, monkeypatch, capsys
):
    """DART: the env executes expert action + noise, the dataset holds the expert's own action."""
    from fastdp.envs import make_expert

    plain, noisy = tmp_path / "plain.zarr", tmp_path / "noisy.zarr"
    assert run_cli(monkeypatch, capsys, *short(plain, "--episodes", "1", "--seed", "5"))[0] == 0
    args = short(noisy, "--episodes", "1", "--seed", "5", "--action-noise", "0.3")
    assert run_cli(monkeypatch, capsys, *args)[0] == 0
    a, b = arrays(plain), arrays(noisy)
    np.testing.assert_array_equal(a["full_state"][0], b["full_state"][0])  # the same scene
    assert not np.allclose(a["full_state"][1:], b["full_state"][1:], atol=1e-3)  # pushed off it
    expert = make_expert("metaworld/reach")
    answers = np.stack([expert.act(state) for state in b["full_state"]])
    np.testing.assert_allclose(b["action"], answers, atol=1e-5)  # the expert's, without noise
    assert ReplayBuffer.open(noisy).attrs["action_noise"] == 0.3
    assert ReplayBuffer.open(plain).attrs["action_noise"] == 0.0
    # the same noise again from the same seed; resuming with another noise is refused
    again = tmp_path / "again.zarr"
    args = short(again, "--episodes", "1", "--seed", "5", "--action-noise", "0.3")
    assert run_cli(monkeypatch, capsys, *args)[0] == 0
    assert_same(b, arrays(again))
    args = short(noisy, "--episodes", "2", "--seed", "5", "--resume")
    code, _, err = run_cli(monkeypatch, capsys, *args)
    assert code == 2 and "collected with action_noise=0.3" in err
    code, _, err = run_cli(monkeypatch, capsys, *short(tmp_path / "x.zarr", "--action-noise", "2"))
    assert code == 2 and "--action-noise must be in [0, 1], got 2.0" in err
    assert not (tmp_path / "x.zarr").exists()


def test_existing_output_unknown_task_and_bad_resume_exit_2(tmp_path, monkeypatch, capsys):
    out = tmp_path / "x.zarr"
    assert run_cli(monkeypatch, capsys, *short(out, "--episodes", "1"))[0] == 0
    before = arrays(out)
    code, _, err = run_cli(monkeypatch, capsys, *short(out, "--episodes", "2"))
    assert code == 2
    assert "already exists; pass --resume" in err
    assert_same(before, arrays(out))  # untouched
    code, _, err = run_cli(
        monkeypatch, capsys, *short(out, "--episodes", "2", "--resume", "--num-points", "32")
    )
    assert code == 2
    assert "collected with num_points=64" in err
    assert_same(before, arrays(out))
    code, _, err = run_cli(
        monkeypatch, capsys, "collect", "metaworld/asembly", "--out", tmp_path / "y.zarr"
    )
    assert code == 2
    assert "did you mean: metaworld/assembly" in err
    assert not (tmp_path / "y.zarr").exists()
    assert run_cli(monkeypatch, capsys, *short(out, "--episodes", "1", "--overwrite"))[0] == 0
    assert_same(before, arrays(out))  # same seed again


def _running(pid: str) -> bool:
    """The process exists and is not a zombie (Linux /proc)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_kill_leaves_complete_episodes_and_resume_finishes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "killed.zarr"
    args = short(out, "--episodes", "40", "--seed", "2")
    proc = subprocess.Popen(
        [sys.executable, "-m", "fastdp.cli.main", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            time.sleep(0.5)
            try:
                if ReplayBuffer.open(out).n_episodes >= 2:
                    break
            except Exception:  # not created yet, or caught mid-write: look again
                continue
        workers = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    # the orphaned workers notice and exit instead of waiting on the pool's queues forever
    deadline = time.time() + 30
    while time.time() < deadline and any(map(_running, workers)):
        time.sleep(0.2)
    assert workers and not any(map(_running, workers))
    buffer = ReplayBuffer.open(out)
    n = buffer.n_episodes
    assert 2 <= n < 40
    for key in buffer.keys():
        assert len(buffer[key]) == buffer.episode_ends[-1]
    assert (
        run_cli(
            monkeypatch, capsys, *short(out, "--episodes", str(n + 2), "--seed", "2", "--resume")
        )[0]
        == 0
    )
    fresh = tmp_path / "fresh.zarr"
    assert (
        run_cli(monkeypatch, capsys, *short(fresh, "--episodes", str(n + 2), "--seed", "2"))[0] == 0
    )
    # Which attempt each episode came from: a mismatch below then says whether the resume
    # skipped or repeated an attempt, or replayed the right one differently.
    provenance = ("episode_attempts", "episode_seeds", "next_attempt")
    resumed = {key: ReplayBuffer.open(out).attrs[key] for key in provenance}
    assert resumed == {key: ReplayBuffer.open(fresh).attrs[key] for key in provenance}, (n, resumed)
    assert_same(arrays(fresh), arrays(out))


@pytest.mark.parametrize("left", ["attributes behind", "counter behind"])
def test_resume_after_kill_between_commit_and_attributes(tmp_path, monkeypatch, capsys, left):
    out = tmp_path / "lag.zarr"
    assert run_cli(monkeypatch, capsys, *short(out, "--episodes", "2", "--seed", "3"))[0] == 0
    expected = arrays(out)
    buffer = ReplayBuffer.open(out, mode="a")
    attrs = buffer.attrs
    if left == "attributes behind":
        # A kill right after the second episode's commit: attributes one episode behind.
        damage = {key: attrs[key][:1] for key in ("episode_seeds", "episode_attempts")}
        damage |= {"episode_success": attrs["episode_success"][:1], "next_attempt": 1}
    else:
        # A kill inside an older fastdp's attribute update (one key at a time): the lists
        # written, next_attempt not. The resume once repeated attempt 1 here.
        damage = {"next_attempt": 1}
    buffer.update_attrs(damage)
    assert (
        run_cli(monkeypatch, capsys, *short(out, "--episodes", "3", "--seed", "3", "--resume"))[0]
        == 0
    )
    resumed = ReplayBuffer.open(out)
    assert resumed.attrs["episode_attempts"] == [0, 1, 2]
    straight = tmp_path / "straight.zarr"
    assert run_cli(monkeypatch, capsys, *short(straight, "--episodes", "3", "--seed", "3"))[0] == 0
    assert_same(arrays(straight), arrays(out))
    np.testing.assert_array_equal(arrays(out)["action"][:24], expected["action"])

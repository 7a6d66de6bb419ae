"""evaluate(): Wilson interval, latency, results.json, videos, Meta-World determinism, crashes."""

from __future__ import annotations

import functools
import json
import math

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import pytest

from fastdp.errors import FastDPError
from fastdp.rollout.evaluate import (
    check_env_fits,
    check_policy_fits,
    evaluate,
    latency_stats,
    wilson_interval,
)
from fastdp.rollout.runner import PolicyCall

Z = 1.959963984540054


def test_wilson_interval_known_values():
    # closed forms: 0/n -> [0, z^2/(n+z^2)], n/n -> [n/(n+z^2), 1]
    assert wilson_interval(0, 20) == pytest.approx((0.0, Z * Z / (20 + Z * Z)))
    assert wilson_interval(0, 20)[1] == pytest.approx(0.16113, abs=1e-5)
    assert wilson_interval(20, 20) == pytest.approx((0.83887, 1.0), abs=1e-5)
    # 10/20 -> 0.2993-0.7007 and 81/263 -> 0.2553-0.3662 (worked by hand to 4 digits)
    assert wilson_interval(10, 20) == pytest.approx((0.29930, 0.70070), abs=1e-5)
    assert wilson_interval(81, 263) == pytest.approx((0.25528, 0.36622), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(7, 13)
    assert lo < 7 / 13 < hi and math.isclose(lo + hi, 2 * (7 / 13 + Z * Z / 26) / (1 + Z * Z / 13))


def test_latency_stats_skip_first_calls_and_split_cold_warm():
    calls = [PolicyCall(1, 0, 100.0)] * 3  # warm-up calls, left out
    calls += [PolicyCall(1, 0, 10.0), PolicyCall(1, 1, 2.0), PolicyCall(1, 1, 4.0)]
    calls += [PolicyCall(2, 1, 6.0)]  # a mixed batch: neither cold nor warm
    stats = latency_stats(calls, workers=2)
    assert stats["n"] == 4 and stats["p50"] == pytest.approx(5.0)
    assert stats["mean"] == pytest.approx(5.5) and stats["batched"] is True
    assert stats["mean_batch"] == pytest.approx(1.25)
    assert stats["cold"] == {"p50": 10.0, "p95": 10.0, "mean": 10.0, "n": 1}
    assert stats["warm"]["n"] == 2 and stats["warm"]["p50"] == pytest.approx(3.0)
    assert stats["warm"]["p95"] == pytest.approx(3.9)


class SquareEnv(gym.Env):
    """A 1-D env: success from step 3 on, 6 steps per episode; gray frames for videos."""

    observation_space = gym.spaces.Dict(
        {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, (2, 3), np.float32),
        }
    )
    action_space = gym.spaces.Box(-1, 1, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.fail = 0, seed % 2 == 1  # odd seeds never succeed
        return self._obs(), {}

    def _obs(self):
        return {"agent_pos": np.array([self.t], "f4"), "point_cloud": np.zeros((2, 3), "f4")}

    def step(self, action):
        self.t += 1
        success = self.t >= 3 and not self.fail
        return self._obs(), float(self.t), self.t >= 6, False, {"success": success}

    def render_rgb(self, width, height):
        return np.full((height, width, 3), 128, np.uint8)


class ZeroPolicy:
    n_obs_steps, horizon, n_action_steps, action_dim = 2, 8, 4, 4
    warmup, warmup_prior = True, "plan"

    def __call__(self, obs, prior, noise, prior_mask=None):
        return np.zeros_like(noise)


def test_results_json_and_videos_mark_success(tmp_path):
    results = evaluate(
        ZeroPolicy(),
        "metaworld/reach",  # only its spec is used: make_base replaces the Meta-World env
        episodes=3,
        seed=4,
        videos=2,
        out_dir=tmp_path,
        make_base=SquareEnv,
        progress=False,
    )
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["n_success"] == results["n_success"] == 2  # seeds 4 and 6; seed 5 fails
    assert on_disk["success_rate"] == pytest.approx(2 / 3)
    assert on_disk["ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert on_disk["mean_steps_to_success"] == 3.0
    assert on_disk["mean_return"] == 21.0  # 1 + 2 + ... + 6 in every episode
    assert [e["seed"] for e in on_disk["per_episode"]] == [4, 5, 6]
    assert [e["steps_to_success"] for e in on_disk["per_episode"]] == [3, None, 3]
    assert on_disk["latency_ms"]["n"] == 3  # 2 chunks x 3 episodes, first 3 calls skipped
    assert on_disk["policy"]["warmup_prior"] == "plan"
    names = [p.rsplit("/", 1)[-1] for p in on_disk["videos"]]
    assert names == ["episode_000_seed4_success.mp4", "episode_001_seed5_fail.mp4"]
    frames = list(imageio.get_reader(on_disk["videos"][0]).iter_data())
    assert len(frames) == 7 and frames[0].shape == (256, 256, 3)  # reset frame + 6 steps
    border = [f[2, 128].astype(int) for f in frames]  # a pixel on the top border
    red, green = np.array([210, 40, 40]), np.array([40, 200, 60])
    assert all(np.abs(b - red).max() < 40 for b in border[:3])  # steps 0-2: not yet
    assert all(np.abs(b - green).max() < 40 for b in border[3:])  # from step 3 on
    assert np.abs(frames[3][128, 128].astype(int) - 128).max() < 10  # the frame itself stays
    failed = list(imageio.get_reader(on_disk["videos"][1]).iter_data())
    assert all(np.abs(f[2, 128].astype(int) - red).max() < 40 for f in failed)


class ReachTowardPointCloud:
    """Deterministic scripted policy: move the hand toward the point-cloud centroid, plus noise."""

    n_obs_steps, horizon, n_action_steps, action_dim = 2, 8, 4, 4
    warmup, warmup_prior = True, "history"

    def __call__(self, obs, prior, noise, prior_mask=None):
        hand = obs["agent_pos"][:, -1, :3]  # (B, 3)
        target = obs["point_cloud"][:, -1].mean(axis=1)  # (B, 3)
        move = np.clip(10 * (target - hand), -1, 1)
        chunk = np.concatenate([move, np.zeros((len(move), 1))], axis=1)[:, None]  # (B, 1, 4)
        return (np.repeat(chunk, self.horizon, axis=1) + 0.3 * noise).astype(np.float32)


def test_metaworld_same_results_for_one_and_two_workers(tmp_path):
    kwargs = dict(episodes=3, seed=11, max_episode_steps=12, progress=False)
    kwargs["env_kwargs"] = {"num_points": 128}
    one = evaluate(ReachTowardPointCloud(), "metaworld/reach", workers=1, **kwargs)
    two = evaluate(
        ReachTowardPointCloud(), "metaworld/reach", workers=2, videos=1, out_dir=tmp_path, **kwargs
    )
    # the video's frames come from the camera of a worker process, through the vector env
    frames = list(imageio.get_reader(two["videos"][0]).iter_data())
    assert len(frames) == 13 and frames[0].shape == (256, 256, 3)
    assert frames[6][20:-20, 20:-20].std() > 10  # a rendered scene, not a blank image
    assert two["workers"] == 2 and two["latency_ms"]["batched"]
    assert one["per_episode"] == two["per_episode"]  # same initial states, returns, successes
    digests = [e["initial_obs_digest"] for e in one["per_episode"]]
    assert len(set(digests)) == 3  # different seeds: different placements
    returns = [e["return"] for e in one["per_episode"]]
    assert len(set(returns)) == 3 and all(e["steps"] == 12 for e in one["per_episode"])


class FailAtStep(gym.Wrapper):
    """Raises in env step `step` of the episode whose reset seed is `seed`."""

    def __init__(self, env, seed, step):
        super().__init__(env)
        self.fail_seed, self.fail_step = seed, step

    def reset(self, *, seed=None, options=None):
        self.armed, self.t = seed == self.fail_seed, 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self.t += 1
        if self.armed and self.t == self.fail_step:
            raise FloatingPointError("MuJoCo state diverged")
        return self.env.step(action)


def test_metaworld_env_crash_is_reported_and_evaluation_goes_on(tmp_path):
    results = evaluate(
        ReachTowardPointCloud(),
        "metaworld/reach",
        episodes=3,
        seed=0,
        max_episode_steps=10,
        env_kwargs={"num_points": 128},
        wrappers=[functools.partial(FailAtStep, seed=1, step=7)],
        out_dir=tmp_path,
        progress=False,
    )
    errors = [e["error"] for e in results["per_episode"]]
    assert errors[0] is None and errors[2] is None
    assert errors[1].startswith("FloatingPointError: MuJoCo state diverged")
    assert results["n_errors"] == 1 and results["episodes"] == 3
    assert [e["steps"] for e in results["per_episode"]] == [10, 6, 10]
    assert json.loads((tmp_path / "results.json").read_text())["per_episode"][1]["error"]


def test_unknown_task_and_wrong_action_dim_are_user_errors():
    with pytest.raises(FastDPError, match="unknown task"):
        evaluate(ZeroPolicy(), "metaworld/no-such-task", episodes=1, progress=False)
    with pytest.raises(FastDPError, match="episodes must be at least 1, got 0"):
        evaluate(ZeroPolicy(), "metaworld/reach", episodes=0, progress=False)
    with pytest.raises(FastDPError, match="max_episode_steps must be at least 1, got 0"):
        evaluate(ZeroPolicy(), "metaworld/reach", max_episode_steps=0, progress=False)
    with pytest.raises(FastDPError, match="videos need an output directory"):
        evaluate(ZeroPolicy(), "metaworld/reach", videos=1, progress=False)
    from fastdp.envs import get_task

    class WideAction(ZeroPolicy):
        action_dim = 24

    with pytest.raises(FastDPError, match="action_dim is 24 but metaworld/reach has 4"):
        check_policy_fits(WideAction(), get_task("metaworld/reach"))


def test_check_env_fits_compares_the_env_spaces():
    shapes = {"action_dim": 4, "agent_pos_dim": 9, "num_points": 256, "point_dim": 3}
    assert check_env_fits(shapes, "metaworld/reach") == {"num_points": 256, "use_rgb": False}
    with pytest.raises(FastDPError, match="agent_pos_dim=39 but metaworld/reach gives 9"):
        check_env_fits({**shapes, "agent_pos_dim": 39}, "metaworld/reach")
    with pytest.raises(FastDPError, match="action_dim=26 but metaworld/reach gives 4"):
        check_env_fits({**shapes, "action_dim": "26"}, "metaworld/reach")  # ONNX metadata: str


# --------------------------------------------------------------------------- the CLI
def tiny_checkpoint(path, action_dim=4, agent_pos_dim=9, task="metaworld/reach"):
    """A real, untrained FastDPPolicy checkpoint (~30k parameters, 64 points)."""
    import torch

    from fastdp.data import LimitsNormalizer
    from fastdp.policy import FastDPPolicy, PolicyConfig

    config = PolicyConfig(
        action_dim=action_dim, agent_pos_dim=agent_pos_dim, num_points=64,
        encoder_channels=(16, 32), encoder_out_dim=16, state_mlp_dims=(16,),
        hidden_dim=32, n_layers=1, diffusion_step_embed_dim=32,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    normalizer = LimitsNormalizer.fit(
        {
            "action": rng.uniform(-1, 1, (50, action_dim)).astype(np.float32),
            "agent_pos": rng.uniform(-1, 1, (50, agent_pos_dim)).astype(np.float32),
            "point_cloud": rng.uniform(-1, 1, (50, 64, 3)).astype(np.float32),
        }
    )
    torch.manual_seed(0)
    policy = FastDPPolicy(config, normalizer)
    policy.save_pretrained(path, ema_state_dict=policy.state_dict(), extra_config={"task": task})
    return path


def fastdp_eval(*args):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "fastdp.cli.main", "eval", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)


def test_eval_cli_user_mistakes_are_one_line_exit_2(tmp_path):
    wide = tiny_checkpoint(tmp_path / "wide", action_dim=5)
    done = fastdp_eval(wide, "--episodes", 1)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "error: the policy expects action_dim=5 but metaworld/reach gives 4: it was trained for "
        "another task or observation setting"
    ]
    assert "Traceback" not in done.stderr
    # the other user mistakes in-process (same code path, no interpreter start-up)
    from typer.testing import CliRunner

    from fastdp.cli.main import app

    state = tiny_checkpoint(tmp_path / "state", agent_pos_dim=39)
    result = CliRunner().invoke(app, ["eval", str(state), "--episodes", "1"])
    assert isinstance(result.exception, FastDPError)
    assert "agent_pos_dim=39 but metaworld/reach gives 9" in str(result.exception)
    result = CliRunner().invoke(app, ["eval", str(wide), "--env", "metaworld/reachh"])
    assert isinstance(result.exception, FastDPError)
    assert "unknown task 'metaworld/reachh'" in str(result.exception)
    result = CliRunner().invoke(app, ["eval", str(tmp_path / "nope")])
    assert isinstance(result.exception, FastDPError) and "no such run" in str(result.exception)
    result = CliRunner().invoke(app, ["eval", str(wide), "--prior", "future"])
    assert "--prior must be one of history, plan" in str(result.exception)
    assert not (tmp_path / "wide" / "eval").exists()


def test_eval_cli_torch_and_onnx_play_the_same_episodes(tmp_path):
    from typer.testing import CliRunner

    from fastdp.cli.main import app
    from fastdp.export import export_run

    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    args = ["--episodes", "2", "--steps", "8", "--prior", "plan"]
    done = CliRunner().invoke(app, ["eval", str(ckpt), *args, "--out", str(tmp_path / "torch")])
    assert done.exit_code == 0, done.output
    assert "fastdp eval: metaworld/reach" in done.output and "policy latency" in done.output
    torch_results = json.loads((tmp_path / "torch" / "results.json").read_text())
    assert torch_results["task"] == "metaworld/reach" and torch_results["episodes"] == 2
    assert [e["steps"] for e in torch_results["per_episode"]] == [8, 8]
    assert torch_results["policy"]["warmup_prior"] == "plan"
    assert torch_results["policy"]["warmup"] is True
    assert torch_results["latency_ms"]["n"] == 1  # 2 episodes x 2 chunks, first 3 calls skipped

    export_run(ckpt, tmp_path / "tiny.onnx", verify=False)
    onnx_args = ["eval", "--onnx", str(tmp_path / "tiny.onnx"), *args]  # task from metadata
    done = CliRunner().invoke(app, onnx_args)
    assert done.exit_code == 0, done.output
    onnx_results = json.loads((tmp_path / "tiny_eval" / "results.json").read_text())
    assert onnx_results["task"] == "metaworld/reach"
    assert onnx_results["policy"]["warmup_prior"] == "plan"
    for a, b in zip(torch_results["per_episode"], onnx_results["per_episode"], strict=True):
        assert a["initial_obs_digest"] == b["initial_obs_digest"]
        assert a["return"] == pytest.approx(b["return"], rel=1e-4)  # same actions up to ~1e-6


def test_eval_cli_cold_steps_sets_the_cold_ddim_steps(tmp_path):
    from typer.testing import CliRunner

    from fastdp.cli.main import app

    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    args = ["eval", str(ckpt), "--episodes", "1", "--steps", "8", "--no-warmup", "--cold-steps"]
    done = CliRunner().invoke(app, [*args, "3", "--out", str(tmp_path / "cold3")])
    assert done.exit_code == 0, done.output
    policy = json.loads((tmp_path / "cold3" / "results.json").read_text())["policy"]
    assert policy["num_steps"] == 3 and policy["warmup"] is False
    refused = CliRunner().invoke(app, [*args, "0"])
    assert isinstance(refused.exception, FastDPError) and "--cold-steps must be >= 1" in str(
        refused.exception
    )


def test_eval_cli_action_steps_replans_more_often_torch_and_onnx(tmp_path):
    from typer.testing import CliRunner

    from fastdp.cli.main import app
    from fastdp.export import export_run

    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    export_run(ckpt, tmp_path / "tiny.onnx", verify=False)
    args = ["--episodes", "2", "--steps", "8", "--action-steps"]
    for source, out in (([str(ckpt)], "torch"), (["--onnx", str(tmp_path / "tiny.onnx")], "onnx")):
        done = CliRunner().invoke(app, ["eval", *source, *args, "1", "--out", str(tmp_path / out)])
        assert done.exit_code == 0, done.output
        results = json.loads((tmp_path / out / "results.json").read_text())
        assert results["policy"]["n_action_steps"] == 1
        assert [e["steps"] for e in results["per_episode"]] == [8, 8]
        assert results["latency_ms"]["n"] == 13  # 2 x 8 one-action chunks, first 3 calls skipped
    for bad in ("0", "9"):  # the tiny policy's T_p is 8
        refused = CliRunner().invoke(app, ["eval", str(ckpt), *args, bad])
        assert isinstance(refused.exception, FastDPError)
        assert f"--action-steps must be 1 to T_p=8, not {bad}" in str(refused.exception)


def test_eval_cli_warm_start_options(tmp_path):
    from typer.testing import CliRunner

    from fastdp.cli.main import app
    from fastdp.policy import FastDPPolicy

    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    scheduler = FastDPPolicy.from_pretrained(ckpt).scheduler
    args = ["eval", str(ckpt), "--episodes", "1", "--steps", "8"]

    def used(*flags, name):
        done = CliRunner().invoke(app, [*args, *flags, "--out", str(tmp_path / name)])
        assert done.exit_code == 0, done.output
        assert "denoising" in done.output and "warm: history prior" in done.output
        return json.loads((tmp_path / name / "results.json").read_text())["policy"]

    forward = used("--warmup-start", "0.5", "--warmup-noise", "forward", name="fwd")
    assert forward["warmup_start"] == "0.5" and forward["warmup_start_timestep"] == 50
    assert forward["warmup_std"] == pytest.approx(scheduler.forward_std(50))
    paper = used("--warmup-start", "matched", name="paper")  # the trained forward noise -> 0.1
    assert (paper["warmup_start_timestep"], paper["warmup_std"]) == (5, 0.1)
    fixed = used("--warmup-noise", "0.2", name="fixed")  # start as trained: 0.3
    assert (fixed["warmup_start_timestep"], fixed["warmup_std"]) == (30, 0.2)
    for bad in (
        ["--warmup-noise", "loud"],
        ["--warmup-start", "matched", "--warmup-noise", "forward"],
    ):
        refused = CliRunner().invoke(app, [*args, *bad])
        assert isinstance(refused.exception, FastDPError)  # fastdp main turns it into exit 2

"""`fastdp train` / `fastdp.training.train`: loss goes down, resume continuity, kill safety, NaN
stop, EMA and schedule math, bad input. Tiny configs on tiny synthetic datasets."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from helpers import run_cli, write_dp3_zarr
from safetensors.torch import load_file
from typer.testing import CliRunner

from fastdp.errors import FastDPError
from fastdp.training import TrainConfig, run_io, train
from fastdp.training.ema import EMA
from fastdp.training.loop import epoch_shard, protocol_score
from fastdp.training.step import lr_lambda

# A policy small enough that an epoch of the tiny dataset takes milliseconds.
TINY_POLICY = {
    "n_layers": 1,
    "hidden_dim": 32,
    "diffusion_step_embed_dim": 32,
    "encoder_channels": [16, 32],
    "encoder_out_dim": 16,
    "state_mlp_dims": [16, 16],
    "d_state": 4,
    "num_inference_steps": 2,
}
N_POINTS, STATE_DIM, ACTION_DIM = 24, 5, 3
STEPS_PER_EPOCH = math.ceil(3 * 20 / 8)  # 3 episodes of 20 steps, batch 8


def tiny_config(**overrides) -> TrainConfig:
    values = {"epochs": 4, "batch_size": 8, "lr": 1e-3, "lr_warmup_steps": 3}
    values.update(checkpoint_every=2, device="cpu", threads=1)
    values.update(overrides)
    return TrainConfig(**values)


def synthetic_episodes(n_episodes=3, steps=20, seed=0, state_dim=STATE_DIM, action_dim=ACTION_DIM):
    """Episodes whose action is a smooth function of the state (something to learn)."""
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(state_dim, action_dim))
    for _ in range(n_episodes):
        t = np.linspace(0, 1, steps)[:, None]
        state = np.sin(3 * t + rng.normal(size=(1, state_dim))).astype(np.float32)
        points = rng.normal(size=(steps, N_POINTS, 3)).astype(np.float32) + state[:, None, :3]
        yield {"point_cloud": points, "state": state, "action": np.tanh(state @ weights)}


def write_dataset(path: Path, task: str | None = None, **kwargs) -> Path:
    from fastdp.data import ReplayBuffer

    buffer = ReplayBuffer.create(path, attrs={"task": task})
    for episode in synthetic_episodes(**kwargs):
        buffer.append_episode(episode)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "tiny.zarr")


def weights(checkpoint: Path, name: str = "model.safetensors") -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint / name))


def epochs_logged(run: Path) -> list[int]:
    return [r["epoch"] for r in run_io.read_metrics(run / "metrics.jsonl")]


# --------------------------------------------------------------------------- math


def test_ema_decay_and_update_match_dp_formula():
    ema = EMA(torch.nn.Linear(1, 1, bias=False))
    assert ema.decay(0) == 0.0 and ema.decay(1) == 0.0
    assert ema.decay(2) == pytest.approx(1 - 2**-0.75)
    assert ema.decay(10**9) == 0.9999
    model = torch.nn.Linear(1, 1, bias=False)
    expected = None
    for k, value in enumerate([1.0, 2.0, 4.0, -3.0]):
        model.weight.data.fill_(value)
        ema.step(model)
        decay = ema.decay(k)
        expected = value if expected is None else decay * expected + (1 - decay) * value
        assert float(ema.model.weight) == pytest.approx(expected, rel=1e-6)
    assert ema.state_dict() == {"optimization_step": 4}


def test_lr_schedule_warmup_then_cosine_to_zero():
    factor = lr_lambda(total_steps=110, warmup_steps=10)
    assert factor(0) == 0.0 and factor(5) == pytest.approx(0.5) and factor(10) == 1.0
    assert factor(60) == pytest.approx(0.5) and factor(110) == pytest.approx(0.0, abs=1e-12)


def test_epoch_shards_are_seeded_full_batches_that_cover_every_sample():
    shards = [epoch_shard(10, seed=3, epoch=1, rank=r, world=2, batch_size=2) for r in range(2)]
    assert [len(s) for s in shards] == [6, 6]  # 10 samples -> 3 full batches of 2 per rank
    assert set(np.concatenate(shards)) == set(range(10))
    np.testing.assert_array_equal(shards[0], epoch_shard(10, 3, 1, 0, 2, 2))
    assert not np.array_equal(epoch_shard(10, 3, 1, 0, 1), epoch_shard(10, 3, 2, 0, 1))
    single = epoch_shard(10, 3, 1, 0, 1, batch_size=4)
    assert len(single) == 12 and sorted(single[:10]) == list(range(10))  # a permutation, padded


def test_epoch_shards_of_consecutive_windows_are_shuffled_runs_that_cover_every_sample():
    order = epoch_shard(103, seed=3, epoch=1, rank=0, world=1, batch_size=8, consecutive=4)
    assert len(order) == 104 and sorted(order[:103]) == list(range(103))
    steps = np.diff(order[:103])
    assert (steps == 1).sum() >= 103 - 2 * 27  # runs of 4 (cut at both ends): mostly +1 steps
    assert not np.array_equal(order[:103], np.sort(order[:103]))  # the runs are shuffled
    other = epoch_shard(103, seed=3, epoch=2, rank=0, world=1, batch_size=8, consecutive=4)
    assert not np.array_equal(order, other)  # each epoch its own runs (and offsets)
    # consecutive=1 is the plain seeded permutation
    np.testing.assert_array_equal(
        epoch_shard(103, 3, 1, 0, 1, 8, consecutive=1)[:103],
        np.random.default_rng([3, 1]).permutation(103),
    )
    ranks = [epoch_shard(103, 3, 1, r, 2, 8, consecutive=4) for r in range(2)]
    assert [len(s) for s in ranks] == [56, 56] and set(np.concatenate(ranks)) == set(range(103))


def test_protocol_score_is_mean_of_five_best():
    assert protocol_score([0.1, 0.9, 0.5, 0.7, 0.8, 0.6, 0.2]) == pytest.approx(0.7)
    assert protocol_score([0.4, 0.6]) == pytest.approx(0.5) and protocol_score([]) is None


# --------------------------------------------------------------------------- training runs


def test_tiny_training_loss_goes_down_and_writes_the_run(dataset, tmp_path):
    from fastdp.policy import FastDPPolicy

    run = tmp_path / "run"
    config = tiny_config(epochs=30, checkpoint_every=10, lr=2e-3)
    result = train(dataset, run, TINY_POLICY, config, progress=False)
    losses = [r["loss"] for r in run_io.read_metrics(run / "metrics.jsonl")]
    assert len(losses) == 30 and all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3])
    saved = json.loads((run / "config.json").read_text())
    assert saved["policy"]["action_dim"] == ACTION_DIM and saved["policy"]["num_points"] == N_POINTS
    assert saved["train"]["epochs"] == 30 and saved["dataset"] == str(dataset.resolve())
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == [
        "epoch_0010", "epoch_0020", "epoch_0030", "final", "latest",
    ]  # fmt: skip
    assert os.readlink(ckpts / "latest") == os.readlink(ckpts / "final") == "epoch_0030"
    assert (ckpts / "final" / run_io.TRAINER_STATE).is_file()
    assert not (ckpts / "epoch_0010" / run_io.TRAINER_STATE).exists()  # pruned: weights only
    assert (run / "loss.png").stat().st_size > 1000 and not (run / "success.png").exists()
    assert result.summary["epochs"] == 30 and result.summary["steps"] == 30 * STEPS_PER_EPOCH
    # the EMA differs from the raw weights and is what from_pretrained loads by default
    raw, averaged = weights(ckpts / "final"), weights(ckpts / "final", "ema.safetensors")
    assert any(not torch.equal(raw[k], averaged[k]) for k in raw)
    loaded = FastDPPolicy.from_pretrained(run)
    for name, value in loaded.state_dict().items():
        torch.testing.assert_close(value, result.ema_policy.state_dict()[name], rtol=0, atol=0)


def test_resume_continues_bit_for_bit(dataset, tmp_path):
    straight, staged = tmp_path / "straight", tmp_path / "staged"
    train(dataset, straight, TINY_POLICY, tiny_config(), progress=False)
    first = train(dataset, staged, TINY_POLICY, tiny_config(), progress=False, stop_after_epoch=2)
    assert first.summary["epochs"] == 2 and "stopped after epoch 2" in first.summary["stopped"]
    assert os.readlink(staged / "checkpoints" / "final") == "epoch_0002"
    second = train(dataset, staged, resume=True, progress=False)  # configs from the run
    assert second.summary["steps"] == 4 * STEPS_PER_EPOCH and epochs_logged(staged) == [1, 2, 3, 4]
    for name in ("model.safetensors", "ema.safetensors"):
        a = weights(straight / "checkpoints" / "final", name)
        b = weights(staged / "checkpoints" / "final", name)
        for key in a:
            assert torch.equal(a[key], b[key]), f"{name}:{key} differs after resume"
    a = run_io.read_metrics(straight / "metrics.jsonl")
    b = run_io.read_metrics(staged / "metrics.jsonl")
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    assert [r["lr"] for r in a] == [r["lr"] for r in b]


KILL_SCRIPT = """
import sys
from fastdp.training import TrainConfig, train
train(sys.argv[1], sys.argv[2], {policy!r}, TrainConfig(epochs=100000, batch_size=8,
      checkpoint_every=1, device="cpu", threads=1), progress=False)
"""


def test_kill_mid_training_leaves_a_loadable_latest_and_resume_goes_on(dataset, tmp_path):
    from fastdp.policy import FastDPPolicy

    run = tmp_path / "run"
    script = KILL_SCRIPT.format(policy=TINY_POLICY)
    proc = subprocess.Popen([sys.executable, "-c", script, str(dataset), str(run)])
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            if len(list((run / "checkpoints").glob("epoch_*"))) >= 3:
                break
            time.sleep(0.05)
        else:
            pytest.fail("training did not write 3 checkpoints in time")
        time.sleep(0.137)  # somewhere inside a later epoch or checkpoint write
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=20)
    latest = run / "checkpoints" / "latest"
    epoch = run_io.load_trainer_state(latest)["epoch"]
    assert epoch >= 3 and os.readlink(latest) == run_io.checkpoint_name(epoch)
    policy = FastDPPolicy.from_pretrained(latest)
    assert sum(p.numel() for p in policy.parameters()) > 0
    config = TrainConfig(epochs=100000, batch_size=8, checkpoint_every=1, device="cpu", threads=1)
    result = train(
        dataset, run, TINY_POLICY, config, resume=True, progress=False, stop_after_epoch=epoch + 1
    )
    assert result.summary["steps"] == (epoch + 1) * STEPS_PER_EPOCH
    assert epochs_logged(run) == list(range(1, epoch + 2))
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp")]


def test_interrupted_checkpoint_write_leaves_latest_untouched(tmp_path):
    checkpoints = tmp_path / "checkpoints"
    run_io.write_checkpoint_dir(
        checkpoints, "epoch_0001", lambda d: (d / "model.safetensors").write_text("1"), None
    )
    run_io.point_link(checkpoints, "latest", "epoch_0001")

    def dies_half_way(directory: Path) -> None:
        (directory / "model.safetensors").write_text("half")
        raise KeyboardInterrupt  # as a kill in the middle of writing

    with pytest.raises(KeyboardInterrupt):
        run_io.write_checkpoint_dir(checkpoints, "epoch_0002", dies_half_way, None)
    assert os.readlink(checkpoints / "latest") == "epoch_0001"
    assert (checkpoints / "latest" / "model.safetensors").read_text() == "1"
    assert not (checkpoints / "epoch_0002").exists()
    run_io.clean_stale(checkpoints)  # what a resumed run does first
    assert sorted(p.name for p in checkpoints.iterdir()) == ["epoch_0001", "latest"]


def test_nan_in_data_stops_with_clear_error_and_keeps_last_checkpoint(tmp_path):
    data = write_dataset(tmp_path / "data.zarr")
    run = tmp_path / "run"
    train(data, run, TINY_POLICY, tiny_config(), progress=False, stop_after_epoch=2)
    before = weights(run / "checkpoints" / "latest")
    actions = zarr.open_group(str(data), mode="a")["data/action"]
    actions[10] = np.nan  # the normalizer of the run is finite; the data is not
    with pytest.raises(FastDPError, match=r"non-finite loss \(nan\) at epoch 3.*epoch_0002"):
        train(data, run, TINY_POLICY, tiny_config(), resume=True, progress=False)
    after = weights(run / "checkpoints" / "latest")
    assert os.readlink(run / "checkpoints" / "latest") == "epoch_0002"
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert run_io.load_trainer_state(run / "checkpoints" / "latest")["epoch"] == 2


# --------------------------------------------------------------------------- CLI


def dp3_episodes(episode_lengths=(15, 12)) -> list[dict]:
    """Synthetic episodes cut to `episode_lengths`, for a buffer written the way DP3 writes one."""
    episodes = list(synthetic_episodes(len(episode_lengths), max(episode_lengths)))
    keys = ("point_cloud", "state", "action")
    return [{k: e[k][:n] for k in keys} for e, n in zip(episodes, episode_lengths, strict=True)]


def cli(*args: str):
    from fastdp.cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def tiny_config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "config.json"
    train_section = {"batch_size": 8, "lr_warmup_steps": 2, "device": "cpu", "threads": 1}
    path.write_text(json.dumps({"policy": TINY_POLICY, "train": train_section}))
    return path


def test_cli_trains_a_dp3_layout_zarr_and_config_file_reproduces(tmp_path, tiny_config_file):
    episodes = dp3_episodes()
    full_state = np.zeros((sum(len(e["action"]) for e in episodes), 7), np.float32)  # unused key
    data = write_dp3_zarr(tmp_path / "dp3.zarr", episodes, extra={"full_state": full_state})
    run = tmp_path / "run"
    result = cli("train", data, "--out", run, "--config", tiny_config_file, "--epochs", 2,
                 "--consecutive-windows", 3, "--no-progress")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "fastdp train" in result.output and "epochs / steps" in result.output
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["epochs"] == 2 and saved["train"]["batch_size"] == 8
    assert saved["train"]["consecutive_windows"] == 3
    assert saved["policy"]["n_layers"] == 1 and saved["policy"]["agent_pos_dim"] == STATE_DIM
    # the saved config.json reproduces the run: same weights
    again = cli("train", data, "--out", tmp_path / "again", "--config", run, "--no-progress")
    assert again.exit_code == 0, again.output
    a, b = weights(run / "checkpoints/final"), weights(tmp_path / "again/checkpoints/final")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_max_train_episodes_trains_on_a_seeded_subset_and_records_it(
    dataset, tmp_path, tiny_config_file
):
    def run_with(name, *extra):
        result = cli("train", dataset, "--out", tmp_path / name, "--config", tiny_config_file,
                     "--epochs", 1, "--no-progress", *extra)  # fmt: skip
        assert result.exit_code == 0, result.output
        saved = json.loads((tmp_path / name / "config.json").read_text())
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        return saved, summary

    saved, summary = run_with("all")
    assert saved["train"]["max_train_episodes"] is None and saved["train_episodes"] == [0, 1, 2]
    assert summary["steps"] == STEPS_PER_EPOCH
    saved, summary = run_with("two", "--max-train-episodes", 2)
    assert saved["train"]["max_train_episodes"] == 2
    assert len(saved["train_episodes"]) == 2 and set(saved["train_episodes"]) <= {0, 1, 2}
    assert summary["steps"] == math.ceil(2 * 20 / 8)  # 2 of the 3 episodes of 20 steps, batch 8
    again, _ = run_with("two-again", "--max-train-episodes", 2)
    assert again["train_episodes"] == saved["train_episodes"]  # the choice is seeded
    with pytest.raises(FastDPError, match="max_train_episodes must be at least 1"):
        tiny_config(max_train_episodes=0)


def test_cli_bad_input_is_one_line_and_exit_2(dataset, tmp_path, tiny_config_file, capsys,
                                              monkeypatch):  # fmt: skip
    def check(args, message):
        code, _, err = run_cli(monkeypatch, capsys, *args)
        assert code == 2, err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) <= 2

    base = ["train", "--config", tiny_config_file, "--epochs", 1, "--no-progress"]
    check([*base, tmp_path / "missing.zarr", "--out", tmp_path / "r0"], "no dataset at")
    no_action = tmp_path / "no_action.zarr"
    root = zarr.open_group(str(no_action), mode="w", zarr_format=2)
    root.create_group("data").create_array("state", shape=(4, 2), dtype="float32")
    root.create_group("meta").create_array("episode_ends", shape=(1,), dtype="int64")[:] = [4]
    check([*base, no_action, "--out", tmp_path / "r1"], "point_cloud")
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"policy": {**TINY_POLICY, "action_dim": 7}}))
    check(["train", dataset, "--out", tmp_path / "r2", "--config", wrong], "action_dim=7")
    wrong.write_text(json.dumps({"policy": {**TINY_POLICY, "backbone": "transformer"}}))
    check(["train", dataset, "--out", tmp_path / "r2", "--config", wrong], "unknown backbone")
    assert not (tmp_path / "r2").exists()
    run = tmp_path / "run"
    assert cli(*base, dataset, "--out", run).exit_code == 0
    check([*base, dataset, "--out", run], "exists; pass --resume")
    check(["train", dataset, "--out", run, "--resume", "--backbone", "unet"], "backbone")
    check(["train", dataset, "--out", tmp_path / "none", "--resume"], "nothing to resume")
    check([*base, dataset, "--out", tmp_path / "r3", "--backbone", "transformer"], "--backbone")
    check([*base, dataset, "--out", tmp_path / "r4", "--consecutive-windows", 0],
          "consecutive_windows must be at least 1")  # fmt: skip


def test_rollouts_during_training_feed_metrics_summary_and_plot(tmp_path, monkeypatch):
    """The evaluator's rollouts are scripted here (tests/test_evaluate.py covers them); what is
    checked is the bookkeeping: which policy is evaluated, metrics, DP3 score, plot, log lines."""
    import io

    from rich.console import Console

    data = write_dataset(tmp_path / "mw.zarr", task="metaworld/assembly", state_dim=9, action_dim=4)
    rates = [0.2, 0.6, 0.4, 0.9, 0.8, 0.1, 0.5]
    calls = []

    def scripted_evaluate(policy, task_id, episodes, seed, workers, env_kwargs, progress):
        calls.append({"policy": policy, "task": task_id, "seed": seed, "env_kwargs": env_kwargs})
        rate = rates[len(calls) - 1]
        n = round(rate * episodes)
        return {"success_rate": rate, "n_success": n, "episodes": episodes, "ci95": [0.0, 1.0]}

    monkeypatch.setattr("fastdp.rollout.evaluate.evaluate", scripted_evaluate)
    log = io.StringIO()
    config = tiny_config(epochs=7, eval_every=1, eval_episodes=10, checkpoint_every=7)
    result = train(data, tmp_path / "run", TINY_POLICY, config, console=Console(file=log))
    assert [c["task"] for c in calls] == ["metaworld/assembly"] * 7
    assert calls[0]["seed"] == 100_000 and calls[0]["env_kwargs"]["num_points"] == N_POINTS
    assert calls[-1]["policy"].n_action_steps == 4  # the runner callable around the EMA model
    assert result.summary["protocol_score"] == pytest.approx(np.mean([0.9, 0.8, 0.6, 0.5, 0.4]))
    assert result.summary["last_success_rate"] == 0.5
    records = run_io.read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [r["success_rate"] for r in records] == rates
    assert (tmp_path / "run" / "success.png").stat().st_size > 1000
    assert "epoch 4: success 9/10 = 90%" in log.getvalue()


def test_time_budget_stops_after_the_epoch_and_writes_final(dataset, tmp_path):
    run = tmp_path / "run"
    config = tiny_config(epochs=50, checkpoint_every=20, max_minutes=1e-6)
    result = train(dataset, run, TINY_POLICY, config, progress=False)
    assert result.summary["epochs"] == 1 and "time budget" in result.summary["stopped"]
    assert os.readlink(run / "checkpoints" / "final") == "epoch_0001"
    assert epochs_logged(run) == [1]


def test_evaluating_needs_a_task(dataset, tmp_path):
    with pytest.raises(FastDPError, match="names no task; pass --env"):
        train(dataset, tmp_path / "run", TINY_POLICY, tiny_config(eval_every=1), progress=False)
    assert not (tmp_path / "run").exists()  # nothing written before the checks pass


def test_training_puts_torch_thread_count_back(dataset, tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train(dataset, tmp_path / "run", TINY_POLICY, tiny_config(epochs=1), progress=False)
        assert torch.get_num_threads() == 2  # the run used threads=1 only while it trained
    finally:
        torch.set_num_threads(before)


def test_importing_fastdp_training_is_cheap_and_exports_train():
    code = (
        "import sys, fastdp.training as t; cheap = 'torch' not in sys.modules; "
        "from fastdp.training import TrainConfig, train; "
        "print(cheap, callable(train), TrainConfig().epochs)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True", "3000"]


def test_progress_display_prints_log_lines_with_or_without_the_bar():
    import io

    from rich.console import Console

    from fastdp.training.display import TrainProgress

    for enabled in (False, True):
        log = io.StringIO()
        with TrainProgress(enabled, Console(file=log, width=120), 0, 2, 3) as bar:
            for _ in range(3):
                bar.advance(1, 0.25, 1e-4, 64.0)
            bar.print("epoch 1/2  step 3")
        text = log.getvalue()
        assert "epoch 1/2  step 3" in text
        # the bar's last state stays on screen: loss, lr, samples/s, ETA
        shown = ["loss 0.2500  lr 1.0e-04", "64 samples/s", "ETA"]
        assert all(part in text for part in shown) == enabled

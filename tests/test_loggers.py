"""`fastdp train --logger tensorboard|wandb|none`: event files read back with TensorBoard's own
reader, an offline W&B run directory, the missing extra, old configs without the field."""

from __future__ import annotations

import json
import sys

import pytest
from helpers import run_cli
from test_train import TINY_POLICY, tiny_config, write_dataset

from fastdp.errors import FastDPError
from fastdp.training import TrainConfig, run_io, train
from fastdp.training.loggers import epoch_scalars, flat_config


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data") / "tiny.zarr")


def test_epoch_scalars_and_flat_config():
    record = {"epoch": 2, "step": 16, "loss": 0.5, "lr": 1e-3, "samples_per_s": 100.0,
              "time_s": 30.0, "val_loss": None}  # fmt: skip
    evaluation = {"success_rate": 0.25, "ci95": [0.1, 0.5],
                  "latency_ms": {"n": 3, "p50": 4.0, "p95": 6.0}}  # fmt: skip
    assert epoch_scalars(record, evaluation) == {
        "train/loss": 0.5, "train/lr": 1e-3, "train/samples_per_s": 100.0, "train/epoch": 2.0,
        "time/minutes": 0.5, "eval/success_rate": 0.25, "eval/success_ci95_low": 0.1,
        "eval/success_ci95_high": 0.5, "eval/latency_p50_ms": 4.0, "eval/latency_p95_ms": 6.0,
    }  # fmt: skip
    flat = flat_config({"policy": {"horizon": 8, "dims": [1, 2]}, "task": None})
    assert flat == {"policy.horizon": 8, "policy.dims": "[1, 2]", "task": "null"}


def test_train_logger_tensorboard_scalars_read_back(dataset, tmp_path, monkeypatch, capsys):
    pytest.importorskip("tensorboard", reason="the tracking extra is not installed")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    args = ["--config", _config_file(tmp_path), "--logger", "tensorboard", "--no-progress"]
    code, _, err = run_cli(monkeypatch, capsys, "train", dataset, "--out", run, *args)
    assert code == 0, err
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    metrics = run_io.read_metrics(run / "metrics.jsonl")
    loss = events.Scalars("train/loss")
    # 3 episodes of 20 steps in batches of 8: 8 steps per epoch
    assert [e.step for e in loss] == [r["step"] for r in metrics] == [8, 16, 24, 32]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in metrics], rel=1e-6)
    assert [e.value for e in events.Scalars("train/lr")] == pytest.approx(
        [r["lr"] for r in metrics], rel=1e-6
    )
    assert len(events.Scalars("train/samples_per_s")) == 4
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["logger"] == "tensorboard"
    text = events.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert json.loads(text.strip("`").removeprefix("json\n")) == config


def _config_file(tmp_path, **overrides):
    """A config.json with the tiny policy and training (what --config reads)."""
    path = tmp_path / "tiny_config.json"
    path.write_text(
        json.dumps({"policy": TINY_POLICY, "train": tiny_config(**overrides).to_dict()})
    )
    return path


def test_train_logger_wandb_offline_writes_its_run_directory(dataset, tmp_path, monkeypatch):
    pytest.importorskip("wandb", reason="the tracking extra is not installed")
    monkeypatch.delenv("WANDB_MODE", raising=False)  # offline is fastdp's default
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    train(dataset, run, TINY_POLICY, tiny_config(epochs=2, logger="wandb"), progress=False)
    runs = sorted((run / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list((run / "wandb").iterdir())
    files = {p.name for p in runs[0].iterdir()}
    assert any(name.endswith(".wandb") for name in files), files  # the run's data, to sync later


def test_missing_tracking_package_is_one_line_before_the_run_is_touched(
    dataset, tmp_path, monkeypatch, capsys
):
    for name, module in (("tensorboard", "tensorboard"), ("wandb", "wandb")):
        monkeypatch.setitem(sys.modules, module, None)  # `import module` raises ImportError
        run = tmp_path / name
        code, _, err = run_cli(monkeypatch, capsys, "train", dataset, "--out", run, "--config",
                               _config_file(tmp_path), "--logger", name)  # fmt: skip
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert f"--logger {name} needs the tracking extra ({module})" in err
        assert not run.exists()
    with pytest.raises(FastDPError, match=r"pip install 'fastdp\[tracking\]'"):
        train(dataset, tmp_path / "api", TINY_POLICY, tiny_config(logger="wandb"), progress=False)
    code, _, err = run_cli(monkeypatch, capsys, "train", dataset, "--out", tmp_path / "x",
                           "--logger", "mlflow")  # fmt: skip
    assert code == 2 and "--logger must be one of none, tensorboard, wandb" in err


def test_old_config_without_logger_loads_and_logs_nothing(dataset, tmp_path):
    old = tiny_config(epochs=1).to_dict()
    del old["logger"]  # a config.json written before the field existed
    config = TrainConfig.from_dict(old)
    assert config.logger == "none"
    train(dataset, tmp_path / "run", TINY_POLICY, config, progress=False)
    assert not (tmp_path / "run" / "tensorboard").exists()
    assert not (tmp_path / "run" / "wandb").exists()

"""Training logs in the tools people use: TensorBoard, Weights & Biases, or none (the default).

One small interface for the loop: `make_logger(name, run_dir)` before the run directory is
touched (a missing package fails there), `log_epoch(record, evaluation)` after each epoch (the
metrics.jsonl record and, when it ran, the evaluation's results dict; the first call also logs
RUN/config.json as the run's hyper-parameters), `close()`. The packages (the `tracking` extra)
are imported only when their logger is made. W&B runs offline unless WANDB_MODE says otherwise,
so it never needs the network.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from fastdp.errors import FastDPError

LOGGERS = ("none", "tensorboard", "wandb")
TRACKING_HINT = "pip install 'fastdp[tracking]'"


def _import(module: str, logger: str):
    """Import `module` for `--logger logger`, or FastDPError naming the extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise FastDPError(
            f"--logger {logger} needs the tracking extra ({module}): {TRACKING_HINT}"
        ) from exc


def epoch_scalars(record: dict, evaluation: dict | None) -> dict[str, float]:
    """The scalars of one epoch, by tag: train/* from the record, eval/* from the evaluation."""
    names = ("loss", "lr", "samples_per_s", "epoch", "val_loss")
    out = {f"train/{k}": float(record[k]) for k in names if record.get(k) is not None}
    if record.get("time_s") is not None:
        out["time/minutes"] = float(record["time_s"]) / 60
    if evaluation is not None:
        lo, hi = evaluation["ci95"]
        out["eval/success_rate"] = float(evaluation["success_rate"])
        out["eval/success_ci95_low"], out["eval/success_ci95_high"] = float(lo), float(hi)
        latency = evaluation.get("latency_ms") or {}
        if latency.get("n"):
            out["eval/latency_p50_ms"] = float(latency["p50"])
            out["eval/latency_p95_ms"] = float(latency["p95"])
    return out


def flat_config(config: dict, prefix: str = "") -> dict[str, float | int | str | bool]:
    """`{"policy": {"horizon": 4}}` -> `{"policy.horizon": 4}`; lists and None as text."""
    flat = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flat_config(value, f"{name}."))
        elif isinstance(value, bool | int | float | str):
            flat[name] = value
        else:
            flat[name] = json.dumps(value)
    return flat


def _run_config(run_dir: Path) -> dict:
    """RUN/config.json (written before the first epoch): the run's hyper-parameters."""
    path = run_dir / "config.json"
    return json.loads(path.read_text()) if path.is_file() else {}


class NullLogger:
    """`--logger none`: metrics.jsonl and the plots are the record; nothing else is written."""

    def log_epoch(self, record: dict, evaluation: dict | None = None) -> None:
        pass

    def close(self) -> None:
        pass


class TensorBoardLogger(NullLogger):
    """Event files under RUN/tensorboard (`tensorboard --logdir RUN/tensorboard`)."""

    def __init__(self, run_dir: Path):
        _import("tensorboard", "tensorboard")  # torch's writer needs the tensorboard package
        self.run_dir, self.writer = Path(run_dir), None

    def _start(self):
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams

        self.writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard"))
        run_config = _run_config(self.run_dir)
        text = "```json\n" + json.dumps(run_config, indent=2) + "\n```"
        self.writer.add_text("config", text, global_step=0)
        for summary in hparams(flat_config(run_config), {}):  # the HPARAMS tab
            self.writer.file_writer.add_summary(summary)

    def log_epoch(self, record: dict, evaluation: dict | None = None) -> None:
        if self.writer is None:
            self._start()
        for tag, value in epoch_scalars(record, evaluation).items():
            self.writer.add_scalar(tag, value, global_step=int(record["step"]))
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class WandbLogger(NullLogger):
    """A W&B run under RUN/wandb; offline unless WANDB_MODE is set (`wandb sync` uploads it)."""

    def __init__(self, run_dir: Path):
        self.wandb = _import("wandb", "wandb")
        self.run_dir, self.run = Path(run_dir), None

    def _start(self):
        return self.wandb.init(
            project=os.environ.get("WANDB_PROJECT", "fastdp"),
            name=self.run_dir.name,
            dir=str(self.run_dir),
            mode=os.environ.get("WANDB_MODE", "offline"),
            config=_run_config(self.run_dir),
            settings=self.wandb.Settings(console="off", silent=True),
        )

    def log_epoch(self, record: dict, evaluation: dict | None = None) -> None:
        if self.run is None:
            self.run = self._start()
        self.run.log(epoch_scalars(record, evaluation), step=int(record["step"]))

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()


def make_logger(name: str, run_dir: Path) -> NullLogger:
    """The logger `--logger name` asks for; it writes into `run_dir` from its first epoch on."""
    if name not in LOGGERS:
        raise FastDPError(f"--logger must be one of {', '.join(LOGGERS)}, not {name!r}")
    if name == "tensorboard":
        return TensorBoardLogger(run_dir)
    if name == "wandb":
        return WandbLogger(run_dir)
    return NullLogger()

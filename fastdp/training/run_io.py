"""What a training run writes: atomic checkpoints, `metrics.jsonl`, the loss and success plots.

Checkpoint layout (see docs/training.md):

    RUN/checkpoints/epoch_0010/   a complete checkpoint (written to a temp dir, then renamed)
    RUN/checkpoints/latest ->     relative symlink to the newest epoch_XXXX (replaced atomically)
    RUN/checkpoints/final  ->     relative symlink to the checkpoint of the last epoch trained

A directory appears under its final name only when every file in it is written, and a link is
swapped with one `os.replace`, so a kill at any moment leaves `latest` pointing at a loadable
checkpoint. Only the newest checkpoint keeps `trainer_state.pt` (optimizer moments are large);
older ones keep the weights.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from fastdp.errors import FastDPError

TRAINER_STATE = "trainer_state.pt"
_TMP_PREFIX = ".tmp-"


def checkpoint_name(epoch: int) -> str:
    """`epoch_0010` for the checkpoint taken after `epoch` completed epochs."""
    return f"epoch_{epoch:04d}"


def _fsync_tree(path: Path) -> None:
    for file in path.iterdir():
        if file.is_file():
            with open(file, "rb") as handle:
                os.fsync(handle.fileno())


def write_checkpoint_dir(
    checkpoints: Path, name: str, write: Callable[[Path], None], trainer_state: dict | None
) -> Path:
    """Create `checkpoints/name` atomically: `write(tmp)` fills a temp dir, which is renamed."""
    checkpoints.mkdir(parents=True, exist_ok=True)
    tmp = checkpoints / f"{_TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    write(tmp)
    if trainer_state is not None:
        torch.save(trainer_state, tmp / TRAINER_STATE)
    _fsync_tree(tmp)
    target = checkpoints / name
    # A resumed run re-trains epochs a killed run had already saved: the stale one is replaced
    # (the links never point at it, see `clean_stale`).
    _replace_dir(tmp, target, "stale")
    return target


def _replace_dir(tmp: Path, target: Path, tag: str) -> None:
    """Rename directory `tmp` to `target`; an existing `target` is first renamed aside (atomic),
    then deleted, so `target` is never half-written."""
    if target.is_symlink() or target.exists():
        old = target.parent / f"{_TMP_PREFIX}{tag}-{target.name}-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, target)


def point_link(checkpoints: Path, link: str, target_name: str) -> None:
    """Make `checkpoints/link` point at `checkpoints/target_name`, atomically."""
    path = checkpoints / link
    tmp = checkpoints / f"{_TMP_PREFIX}link-{link}-{uuid.uuid4().hex[:8]}"
    try:
        os.symlink(target_name, tmp, target_is_directory=True)
    except OSError:  # no symlinks on this filesystem: copy, then swap by rename
        shutil.copytree(checkpoints / target_name, tmp)
        _replace_dir(tmp, path, "old")
        return
    os.replace(tmp, path)


def link_target(checkpoints: Path, link: str) -> str | None:
    """The checkpoint name `link` points at (None when there is no such link)."""
    path = checkpoints / link
    if path.is_symlink():
        return os.readlink(path)
    return link if path.is_dir() else None


def clean_stale(checkpoints: Path) -> None:
    """Remove temp dirs and links a killed run left behind."""
    if not checkpoints.is_dir():
        return
    for entry in checkpoints.iterdir():
        if entry.name.startswith(_TMP_PREFIX):
            if entry.is_symlink() or entry.is_file():
                entry.unlink()
            else:
                shutil.rmtree(entry, ignore_errors=True)


def prune_trainer_states(checkpoints: Path, keep: Iterable[str | None]) -> None:
    """Delete `trainer_state.pt` from every real checkpoint dir not named in `keep`."""
    keep = {name for name in keep if name}
    for entry in checkpoints.iterdir():
        if entry.is_symlink() or not entry.is_dir() or entry.name in keep:
            continue
        if entry.name.startswith(_TMP_PREFIX):
            continue
        state = entry / TRAINER_STATE
        if state.is_file():
            state.unlink()


def load_trainer_state(checkpoint: Path) -> dict:
    """Read `trainer_state.pt` without unpickling code (`weights_only=True`)."""
    path = checkpoint / TRAINER_STATE
    if not path.is_file():
        raise FastDPError(f"{checkpoint} has no {TRAINER_STATE}; it cannot be resumed")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a truncated or foreign file
        raise FastDPError(f"{path} is unreadable ({type(exc).__name__})") from exc


# --------------------------------------------------------------------------- RNG state


def capture_rng_state() -> dict:
    """torch (CPU and CUDA), numpy and python RNG states as tensors/ints (weights_only safe)."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
        "numpy_has_gauss": int(np_state[3]),
        "numpy_cached_gaussian": float(np_state[4]),
        "python_version": py_version,
        "python_internal": list(py_internal),
        "python_gauss": py_gauss,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    keys = state["numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state(
        (
            "MT19937",
            keys,
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_cached_gaussian"],
        )
    )
    random.setstate(
        (state["python_version"], tuple(state["python_internal"]), state["python_gauss"])
    )
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --------------------------------------------------------------------------- metrics and plots


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f"{_TMP_PREFIX}{path.name}-{uuid.uuid4().hex[:8]}")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_metrics(path: Path) -> list[dict]:
    """Every complete JSON line of `metrics.jsonl` (a line cut by a kill is skipped)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def truncate_metrics(path: Path, last_epoch: int) -> list[dict]:
    """Keep the records of epochs <= `last_epoch` (what the resumed checkpoint has seen)."""
    records = [r for r in read_metrics(path) if r.get("epoch", 0) <= last_epoch]
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))
    return records


def append_metrics(path: Path, record: dict) -> None:
    with open(path, "a") as handle:
        handle.write(json.dumps(record) + "\n")
        handle.flush()


def _save_figure(fig, path: Path) -> None:
    tmp = path.with_name(f"{_TMP_PREFIX}{path.stem}-{uuid.uuid4().hex[:8]}.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def plot_curves(records: list[dict], run_dir: Path) -> None:
    """Write `loss.png` (train and validation loss per epoch) and `success.png` if evaluated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    losses = [r for r in records if "loss" in r]
    if losses:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([r["epoch"] for r in losses], [r["loss"] for r in losses], label="train")
        val = [r for r in records if "val_loss" in r]
        if val:
            ax.plot([r["epoch"] for r in val], [r["val_loss"] for r in val], "o-", label="val")
        if all(r["loss"] > 0 for r in losses):
            ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("diffusion loss")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        _save_figure(fig, run_dir / "loss.png")
        plt.close(fig)
    evals = [r for r in records if "success_rate" in r]
    if evals:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([r["epoch"] for r in evals], [100 * r["success_rate"] for r in evals], "o-")
        ax.set_ylim(-2, 102)
        ax.set_xlabel("epoch")
        ax.set_ylabel("success rate (%)")
        ax.set_title("evaluation of the EMA policy")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        _save_figure(fig, run_dir / "success.png")
        plt.close(fig)


# --------------------------------------------------------------------------- console output


def describe_record(record: dict, epochs: int) -> str:
    """One log line for a metrics record."""
    parts = [f"epoch {record['epoch']}/{epochs}", f"step {record['step']}"]
    parts.append(f"loss {record['loss']:.4f}")
    if "val_loss" in record:
        parts.append(f"val {record['val_loss']:.4f}")
    parts += [f"lr {record['lr']:.2e}", f"{record['samples_per_s']:.0f} samples/s"]
    return "  ".join(parts)


class TrainProgress:
    """A rich bar over the steps of this session: epoch, loss, lr, samples/s, ETA.

    Disabled (`enabled=False`) it shows nothing, but `print` still prints (when a console is
    given), so logs keep the checkpoint and evaluation lines.
    """

    def __init__(self, enabled, console, start_epoch: int, epochs: int, steps_per_epoch: int):
        self.enabled, self.console, self.epochs = enabled, console, epochs
        self.batch_steps = steps_per_epoch
        self._total = max(0, epochs - start_epoch) * steps_per_epoch
        self._bar = None

    def __enter__(self) -> TrainProgress:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                TextColumn("epoch {task.fields[epoch]}/{task.fields[epochs]}"),
                BarColumn(bar_width=20),
                TextColumn("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.1e}"),
                TextColumn("{task.fields[rate]:.0f} samples/s"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=self.console,
            )
            self._bar.__enter__()
            self._task = self._bar.add_task(
                "train", total=self._total, epoch=0, epochs=self.epochs, loss=float("nan"),
                lr=0.0, rate=0.0,
            )  # fmt: skip
        return self

    def advance(self, epoch: int, loss: float, lr: float, samples_per_s: float) -> None:
        if self._bar is not None:
            rate = samples_per_s
            self._bar.update(self._task, advance=1, epoch=epoch, loss=loss, lr=lr, rate=rate)

    def print(self, message: str) -> None:
        if self._bar is not None:
            self._bar.console.print(message, highlight=False)
        elif self.console is not None:
            self.console.print(message, highlight=False)

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.__exit__(*exc)
        return False

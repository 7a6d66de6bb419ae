"""The run directory: `RunDir` (what a training run reads and writes) and its atomic file steps.

    RUN/config.json               the policy and train configs, task, dataset, fastdp version
    RUN/metrics.jsonl             one JSON line per epoch (a line cut by a kill is skipped)
    RUN/summary.json              what the final table prints

    RUN/checkpoints/epoch_0010/   a complete checkpoint (written to a temp dir, then renamed)
    RUN/checkpoints/latest ->     relative symlink to the newest epoch_XXXX (replaced atomically)
    RUN/checkpoints/final  ->     relative symlink to the checkpoint of the last epoch trained
    (the loss and success plots beside them are written by `fastdp.training.plots`)

A directory appears under its final name only when every file in it is written, and a link is
swapped with one `os.replace`, so a kill at any moment leaves `latest` pointing at a loadable
checkpoint. Only the newest checkpoint keeps `trainer_state.pt` (optimizer moments are large);
older ones keep the weights.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

from fastdp.errors import FastDPError

TRAINER_STATE = "trainer_state.pt"
TMP_PREFIX = ".tmp-"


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
    tmp = checkpoints / f"{TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}"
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
        old = target.parent / f"{TMP_PREFIX}{tag}-{target.name}-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        os.rename(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, target)


def point_link(checkpoints: Path, link: str, target_name: str) -> None:
    """Make `checkpoints/link` point at `checkpoints/target_name`, atomically."""
    path = checkpoints / link
    tmp = checkpoints / f"{TMP_PREFIX}link-{link}-{uuid.uuid4().hex[:8]}"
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
        if entry.name.startswith(TMP_PREFIX):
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
        if entry.name.startswith(TMP_PREFIX):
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


# --------------------------------------------------------------------------- text files


def atomic_write_text(path: Path, text: str) -> None:
    """Replace `path` by `text` in one rename (a reader never sees half a file)."""
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}-{uuid.uuid4().hex[:8]}")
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


# --------------------------------------------------------------------------- the run directory


class RunDir:
    """A training run's directory; every write is atomic (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.metrics_path = self.path / "metrics.jsonl"
        self.checkpoints = self.path / "checkpoints"
        self.latest = self.checkpoints / "latest"

    def read_config(self) -> dict | None:
        """The saved `config.json` (None when there is none)."""
        return json.loads(self.config_path.read_text()) if self.config_path.is_file() else None

    def can_resume(self) -> bool:
        return self.config_path.is_file() and self.latest.exists()

    def is_empty(self) -> bool:
        return not self.path.exists() or not any(self.path.iterdir())

    def looks_like_a_run(self) -> bool:
        """Whether it holds what fastdp writes (so that --overwrite may delete it)."""
        return self.config_path.exists() or self.checkpoints.exists()

    def start(self, run_config: dict, overwrite: bool) -> None:
        """Once every check passed: delete the old run (`overwrite`), drop what a killed run left
        behind and write `config.json`."""
        if overwrite and self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        clean_stale(self.checkpoints)
        atomic_write_text(self.config_path, json.dumps(run_config, indent=2) + "\n")

    def latest_name(self) -> str | None:
        """The checkpoint `latest` points at (None before the first)."""
        return link_target(self.checkpoints, "latest")

    def load_trainer_state(self) -> dict:
        """`trainer_state.pt` of `latest`."""
        return load_trainer_state(self.latest)

    def save_checkpoint(
        self, epoch: int, write: Callable[[Path], None], trainer_state: dict, final: bool
    ) -> str:
        """Write `epoch_XXXX` (`write(dir)` puts the weights in), point `latest` (and, `final`,
        `final`) at it, and drop the trainer state of older checkpoints; returns its name."""
        name = checkpoint_name(epoch)
        if self.latest_name() != name:
            write_checkpoint_dir(self.checkpoints, name, write, trainer_state)
            point_link(self.checkpoints, "latest", name)
        if final:
            point_link(self.checkpoints, "final", name)
        prune_trainer_states(self.checkpoints, keep=[name])
        return name

    def read_metrics(self) -> list[dict]:
        return read_metrics(self.metrics_path)

    def truncate_metrics(self, last_epoch: int) -> None:
        """Drop the records after `last_epoch` (epochs a killed run logged but never saved)."""
        truncate_metrics(self.metrics_path, last_epoch)

    def append_metrics(self, record: dict) -> None:
        append_metrics(self.metrics_path, record)

    def write_summary(self, summary: dict) -> None:
        atomic_write_text(self.path / "summary.json", json.dumps(summary, indent=2) + "\n")

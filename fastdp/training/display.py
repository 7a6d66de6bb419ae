"""What a training run prints: the live bar (epoch, loss, lr, samples/s, ETA) and its log lines."""

from __future__ import annotations

from rich.console import Console

from fastdp.progress import ProgressBar, bar_column, elapsed_column, remaining_column, text_column


def describe_record(record: dict, epochs: int) -> str:
    """One log line for a metrics record."""
    parts = [f"epoch {record['epoch']}/{epochs}", f"step {record['step']}"]
    parts.append(f"loss {record['loss']:.4f}")
    if "val_loss" in record:
        parts.append(f"val {record['val_loss']:.4f}")
    parts += [f"lr {record['lr']:.2e}", f"{record['samples_per_s']:.0f} samples/s"]
    return "  ".join(parts)


def describe_evaluation(epoch: int, result: dict, task: str) -> str:
    """One log line for the rollouts after `epoch`."""
    lo, hi = result["ci95"]
    return (
        f"epoch {epoch}: success {result['n_success']}/{result['episodes']} = "
        f"{result['success_rate']:.0%} (95% CI {lo:.0%}-{hi:.0%}) on {task}"
    )


class TrainProgress:
    """A bar over the steps of this session; disabled it shows nothing, but `print` still prints
    (when a console is given), so logs keep the checkpoint and evaluation lines."""

    def __init__(
        self, enabled: bool, console: Console | None, start_epoch: int, epochs: int,
        steps_per_epoch: int,
    ) -> None:  # fmt: skip
        self._start_epoch, self._steps_per_epoch = start_epoch, steps_per_epoch
        self._bar = ProgressBar(
            text_column("epoch {task.fields[epoch]}/{task.fields[epochs]}"),
            bar_column(width=20),
            text_column("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.1e}"),
            text_column("{task.fields[rate]:.0f} samples/s"),
            elapsed_column(),
            text_column("ETA"),
            remaining_column(),
            description="train",
            total=max(0, epochs - start_epoch) * steps_per_epoch,
            console=console,
            enabled=enabled,
            epoch=0, epochs=epochs, loss=float("nan"), lr=0.0, rate=0.0,
        )  # fmt: skip

    def plan(self, epochs: int) -> None:
        """The run now ends after `epochs` (a time budget planned it)."""
        self._bar.update(total=max(0, epochs - self._start_epoch) * self._steps_per_epoch,
                         epochs=epochs)  # fmt: skip

    def advance(self, epoch: int, loss: float, lr: float, samples_per_s: float) -> None:
        """One step done, in (1-based) `epoch`."""
        self._bar.update(advance=1, epoch=epoch, loss=loss, lr=lr, rate=samples_per_s)

    def print(self, message: str) -> None:
        self._bar.print(message, highlight=False)

    def __enter__(self) -> TrainProgress:
        self._bar.start()
        return self

    def __exit__(self, *exc) -> bool:
        self._bar.stop()
        return False

"""The live progress bar of fastdp's long commands (collection, import, evaluation, training).

One rich `Progress` over one task, set up the same way everywhere: it stays on screen when done
(`transient=False`), appears only once work begins (the first `start` or `update`, so a command
that fails its checks prints no empty bar), and has a disabled form that shows nothing but still
prints log lines. Rich only, no torch: every subpackage may import it.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def text_column(template: str) -> ProgressColumn:
    """A column of rich markup; `{task.fields[name]}` reads a field given to `update`."""
    return TextColumn(template)


def bar_column(width: int | None = 40) -> ProgressColumn:
    return BarColumn(bar_width=width)


def count_column() -> ProgressColumn:
    """`3/10`: completed of total."""
    return MofNCompleteColumn()


def elapsed_column() -> ProgressColumn:
    return TimeElapsedColumn()


def remaining_column() -> ProgressColumn:
    """The ETA rich estimates from the recent rate."""
    return TimeRemainingColumn()


class ProgressBar:
    """A rich bar over one task; a context manager that stops it (and leaves it shown) on exit.

    Args:
        columns: rich columns or markup strings, left to right.
        description: the task's `{task.description}`.
        total: the number of units of work (may be given later to `start`).
        console: where to draw and `print` (None: rich's global console).
        enabled: False gives a bar that draws nothing; `print` still prints to `console`.
        fields: the initial values of the `{task.fields[...]}` the columns show.
    """

    def __init__(
        self,
        *columns: str | ProgressColumn,
        description: str = "",
        total: float | None = None,
        console: Console | None = None,
        enabled: bool = True,
        **fields,
    ) -> None:
        self.console = console
        self._progress = Progress(*columns, console=console, transient=False) if enabled else None
        self._description, self._total, self._fields = description, total, fields
        self._task = None

    def start(self, total: float | None = None) -> None:
        """Show the bar and start its clock (once; later calls do nothing)."""
        if self._progress is None or self._task is not None:
            return
        total = self._total if total is None else total
        self._task = self._progress.add_task(self._description, total=total, **self._fields)
        self._progress.start()

    def update(self, **changes) -> None:
        """`Progress.update` of the task (`advance=`, `completed=`, `description=`, fields)."""
        if self._progress is None:
            return
        self.start()
        self._progress.update(self._task, **changes)

    @property
    def elapsed(self) -> float:
        """Seconds since the bar started (0 before, or when disabled)."""
        if self._task is None:
            return 0.0
        return self._progress.tasks[self._task].elapsed or 0.0

    def print(self, message: str, **kwargs) -> None:
        """Print a line above the bar (or to `console` when the bar is disabled)."""
        if self._progress is not None:
            self._progress.console.print(message, **kwargs)
        elif self.console is not None:
            self.console.print(message, **kwargs)

    def stop(self) -> None:
        """Stop redrawing; the bar's last state stays on screen."""
        if self._task is not None:
            self._progress.stop()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False

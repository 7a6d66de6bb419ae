"""`fastdp data info` and `fastdp data show`: look inside a replay buffer (ours or DP3's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.console import Console
from rich.table import Table

from fastdp.data.replay_buffer import ReplayBuffer
from fastdp.data.summary import summarize

data_app = typer.Typer(
    help="Inspect datasets (zarr replay buffers in DP3's layout, format 2 or 3).",
    no_args_is_help=True,
)


def _format_range(lo: np.ndarray | None, hi: np.ndarray | None, per_channel: bool) -> str:
    if lo is None:
        return ""

    def fmt(value: float) -> str:
        if float(value).is_integer() and abs(value) < 1e6:
            return str(int(value))
        return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.4g}"

    pairs = [f"{fmt(a)}..{fmt(b)}" for a, b in zip(lo.tolist(), hi.tolist(), strict=True)]
    if not per_channel:
        return pairs[0]
    return "[" + ", ".join(pairs) + "]"


def _table(title: str) -> Table:
    """A compact left-aligned table that fits 80 columns."""
    return Table(
        title=title,
        title_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        padding=(0, 1, 0, 0),
        title_style="bold",
    )


def _shape(shape: tuple[int, ...]) -> str:
    return str(tuple(int(n) for n in shape))


def _chunk(item) -> str:
    """'100 steps' when only the time axis is chunked (DP3's layout), else the chunk shape."""
    if item.name.startswith("data/") and tuple(item.chunks[1:]) == tuple(item.shape[1:]):
        return f"{item.chunks[0]} steps"
    return _shape(item.chunks)


@data_app.command("info")
def info(
    path: Path = typer.Argument(..., help="Dataset directory (a .zarr replay buffer)."),
    ranges: bool = typer.Option(
        True, "--ranges/--no-ranges", help="Read the data to report per-channel min..max."
    ),
) -> None:
    """Episodes, steps, arrays (shape, dtype, chunks, compression, value ranges) and provenance."""
    summary = summarize(ReplayBuffer.open(path), ranges=ranges)
    console = Console()
    lengths = summary.episode_lengths
    console.print(f"[bold]{summary.path}[/]  (zarr format {summary.zarr_format})", soft_wrap=True)
    if len(lengths):
        length_text = (
            f"episode length min {lengths.min()} / mean {lengths.mean():.1f} / max {lengths.max()}"
        )
    else:
        length_text = "no complete episodes"
    console.print(
        f"episodes [bold]{summary.n_episodes}[/]   steps [bold]{summary.n_steps}[/]   {length_text}"
    )

    compressors = {item.compressor for item in summary.arrays}
    same_compression = len(compressors) == 1
    if same_compression:
        console.print(f"compression: {compressors.pop()} (every array)")
    table = _table("arrays")
    for column in ("array", "shape", "dtype", "chunk"):
        table.add_column(column, no_wrap=True)
    if not same_compression:
        table.add_column("compression", overflow="fold")
    for item in summary.arrays:
        row = [item.name, _shape(item.shape), item.dtype, _chunk(item)]
        table.add_row(*row, *([] if same_compression else [item.compressor]))
    console.print(table)

    if ranges:
        range_table = _table("value ranges (min..max, per channel when the last axis is small)")
        range_table.add_column("array", no_wrap=True)
        range_table.add_column("range", overflow="fold")
        for item in summary.arrays:
            if item.minimum is not None:
                range_table.add_row(
                    item.name, _format_range(item.minimum, item.maximum, item.per_channel)
                )
        console.print(range_table)

    if summary.attrs:
        attrs = _table("provenance (attributes)")
        attrs.add_column("attribute", no_wrap=True)
        attrs.add_column("value", overflow="fold")
        for key, value in sorted(summary.attrs.items()):
            attrs.add_row(key, str(value))
        console.print(attrs)
    else:
        console.print("provenance: no attributes (not written by fastdp)")


@data_app.command("show")
def show(
    path: Path = typer.Argument(..., help="Dataset directory (a .zarr replay buffer)."),
    episode: int = typer.Option(0, "--episode", "-e", help="Episode index (negative from end)."),
    step: int = typer.Option(
        0, "--step", "-s", help="Step within the episode (negative from end)."
    ),
    out: Path = typer.Option(
        None,
        "--out",
        "-o",
        help="Picture to write (.png, .jpg, .pdf); default <dataset>_ep<E>_step<S>.png here.",
    ),
    elev: float = typer.Option(30.0, help="Elevation of the 3-D view in degrees."),
    azim: float = typer.Option(-40.0, help="Azimuth of the 3-D view in degrees."),
    point_size: float = typer.Option(10.0, help="Marker size of the points."),
) -> None:
    """Draw one step's point cloud (3-D and top view) and its camera image when stored."""
    from fastdp.data.plot import draw_step  # matplotlib only when drawing

    buffer = ReplayBuffer.open(path)
    if out is None:
        out = Path(f"{path.name.removesuffix('.zarr')}_ep{episode}_step{step}.png")
    written = draw_step(buffer, episode, step, out, elev=elev, azim=azim, point_size=point_size)
    Console().print(f"wrote [bold]{written}[/]")


@data_app.command("view")
def view(
    path: Path = typer.Argument(..., help="Dataset directory (a .zarr replay buffer)."),
    episode: list[int] = typer.Option(
        None, "--episode", "-e", help="Episode to record (repeat it; default the first 3)."
    ),
    out: Path = typer.Option(None, "--out", "-o", help="Write a Rerun recording (FILE.rrd)."),
    spawn: bool = typer.Option(False, "--spawn", help="Open the Rerun viewer (needs a display)."),
    web: bool = typer.Option(False, "--web", help="Serve the Rerun web viewer until Ctrl-C."),
) -> None:
    """Record episodes (point clouds, robot state, actions, provenance) for the Rerun viewer."""
    from fastdp.viz.dataset import record_dataset  # rerun only when recording
    from fastdp.viz.recording import check_sink, close_recording, import_rerun, open_recording

    check_sink(out, spawn, web)
    import_rerun()  # the missing extra is named before anything is read
    buffer = ReplayBuffer.open(path)
    rec = open_recording(f"data view {buffer.path.name}", out=out, spawn=spawn, web=web)
    logged = record_dataset(rec, buffer, episode)
    console = Console()
    where = f"wrote [bold]{out}[/]" if out is not None else "sent"
    episodes = ", ".join(map(str, logged["episodes"]))
    console.print(f"{where}: episodes {episodes} ({logged['steps']} steps)")
    close_recording(rec, web, console)


def register(app: typer.Typer) -> None:
    """Add the `data` command group to the root app."""
    app.add_typer(data_app, name="data")

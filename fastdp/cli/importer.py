"""`fastdp import minari`: recorded demonstrations (Minari / D4RL Adroit) to a fastdp zarr."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from fastdp.progress import ProgressBar, bar_column, elapsed_column, text_column

import_app = typer.Typer(
    help="Import recorded demonstrations into fastdp's zarr layout (point clouds by state replay).",
    no_args_is_help=True,
)


@import_app.command("minari")
def minari_command(
    source: str = typer.Argument(
        ...,
        help="Minari dataset id in the local Minari folder ($MINARI_DATASETS_PATH or "
        "~/.minari/datasets), e.g. D4RL/door/expert-v2, or the path of a dataset folder.",
    ),
    task: str = typer.Option(..., "--task", help="fastdp task to replay it in, e.g. adroit/door."),
    out: Path = typer.Option(..., "--out", help="Output dataset directory (.zarr)."),
    episodes: int = typer.Option(
        None, "--episodes", help="Stop after this many episodes are kept (default: all)."
    ),
    only_success: bool = typer.Option(
        True,
        "--only-success/--keep-failures",
        help="Keep only episodes whose info['success'] was ever true (default), or all.",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    num_points: int = typer.Option(512, "--num-points", help="Points per point cloud."),
    camera: str = typer.Option(None, "--camera", help="Camera name (default: the task's)."),
    image: bool = typer.Option(False, "--image", help="Also store the camera image (data/img)."),
) -> None:
    """Restore each recorded simulator state, render point cloud + agent_pos, write DP3's layout."""
    from fastdp.sources.minari import EpisodeOutcome, import_minari

    console = Console()
    counts = {"kept": 0, "failed": 0, "unrestorable": 0, "steps": 0}
    bar = ProgressBar(
        text_column("[bold]import[/]"),
        bar_column(),
        text_column("{task.completed}/{task.total} kept, {task.fields[failed]} unsuccessful,"),
        text_column("{task.fields[unrestorable]} unrestorable, {task.fields[rate]} steps/s"),
        elapsed_column(),
        description="import",
        console=console,
        failed=0,
        unrestorable=0,
        rate="-",
    )

    def on_episode(outcome: EpisodeOutcome) -> None:
        counts[outcome.status] += 1
        if outcome.status == "kept":
            counts["steps"] += outcome.steps
        elif outcome.status == "unrestorable":
            bar.print(
                f"[yellow]skipped[/] source episode {outcome.source_id}: "
                f"cannot be restored ({outcome.reason})"
            )
        elapsed = bar.elapsed
        bar.update(
            completed=counts["kept"],
            failed=counts["failed"],
            unrestorable=counts["unrestorable"],
            rate=f"{counts['steps'] / elapsed:.0f}" if elapsed > 0 else "-",
        )

    with bar:
        result = import_minari(
            source,
            task,
            out,
            episodes=episodes,
            only_success=only_success,
            overwrite=overwrite,
            num_points=num_points,
            camera=camera,
            image=image,
            on_start=lambda total: bar.start(total=total),
            on_episode=on_episode,
        )

    console.print(
        f"wrote [bold]{result.path}[/]: {result.n_kept} episodes, {result.n_steps} steps from "
        f"{result.dataset_id} ({result.n_read} read, {result.n_failed} unsuccessful left out, "
        f"{len(result.unrestorable)} unrestorable skipped; largest observation difference after "
        f"restoring {result.max_obs_error:.2g})"
    )
    if result.n_kept == 0:
        hint = " (pass --keep-failures to keep unsuccessful ones)" if result.n_failed else ""
        console.print(f"[yellow]no episode was kept{hint}[/]")
    elif episodes is not None and result.n_kept < episodes:
        console.print(
            f"[yellow]the dataset ran out: {result.n_kept} of the {episodes} episodes asked for[/]"
        )


def register(app: typer.Typer) -> None:
    """Add the `import` command group to the root app."""
    app.add_typer(import_app, name="import")

"""`fastdp collect`: record scripted-expert demonstrations into a DP3-layout zarr dataset."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.console import Console

from fastdp.progress import ProgressBar, bar_column, count_column, elapsed_column, text_column


def collect_command(
    task: str = typer.Argument(..., help="Task id, e.g. metaworld/assembly (see `fastdp tasks`)."),
    episodes: int = typer.Option(10, "--episodes", "-n", help="Number of episodes to keep."),
    out: Path = typer.Option(
        None, "--out", "-o", help="Output dataset directory [default: data/<task>.zarr]."
    ),
    num_points: int = typer.Option(512, "--num-points", help="Points per point cloud."),
    seed: int = typer.Option(
        0, "--seed", help="Base seed; attempt k uses a seed derived from (seed, k)."
    ),
    camera: str = typer.Option(
        None, "--camera", help="Camera to render from [default: the task's]."
    ),
    image: bool = typer.Option(
        False, "--image", help="Also store the 128x128 RGB camera image (data/img)."
    ),
    keep_failures: bool = typer.Option(
        False, "--keep-failures", help="Keep episodes the expert failed too."
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace an existing dataset at --out."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue an interrupted collection at --out."
    ),
    workers: int = typer.Option(
        min(2, os.cpu_count() or 1),
        "--workers",
        "-j",
        help="Parallel worker processes (same data for any number).",
    ),
    max_attempts: int = typer.Option(
        None, "--max-attempts", help="Give up after this many attempts [default: 3 x episodes]."
    ),
    max_episode_steps: int = typer.Option(
        None,
        "--max-episode-steps",
        help="Episode length [default: the task's, 200 for Meta-World].",
    ),
    expert_config: list[str] = typer.Option(
        None,
        "--expert-config",
        help="Planner setting of the Adroit MPC expert, KEY=VALUE, repeatable "
        "(samples, horizon, iterations, knots, noise_std, temperature, replan_every, threads, "
        "smoothness, restarts, hold_radius; docs/adroit.md).",
    ),
    action_noise: float = typer.Option(
        0.0,
        "--action-noise",
        help="DART: execute each expert action plus Gaussian noise of this std (normalized "
        "action units, 0-1) and record the expert's own action, so the demonstrations show "
        "corrections [default: 0, no noise].",
    ),
) -> None:
    """Run the task's scripted expert for full episodes and save the successful ones."""
    from fastdp.envs.registry import get_task
    from fastdp.errors import FastDPError
    from fastdp.sources.collect import CollectConfig, collect

    spec = get_task(task)
    settings = {}
    for item in expert_config or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise FastDPError(f"--expert-config takes KEY=VALUE, got {item!r}")
        settings[key.strip()] = value.strip()
    out = out if out is not None else Path("data") / f"{spec.id.replace('/', '_')}.zarr"
    config = CollectConfig(
        task=spec.id,
        episodes=episodes,
        out=out,
        num_points=num_points,
        seed=seed,
        camera=camera,
        image=image,
        keep_failures=keep_failures,
        overwrite=overwrite,
        resume=resume,
        workers=workers,
        max_attempts=max_attempts,
        max_episode_steps=max_episode_steps,
        expert_config=settings or None,
        action_noise=action_noise,
    )
    console = Console()
    bar = ProgressBar(
        text_column("[bold]{task.description}"),
        bar_column(),
        count_column(),
        text_column("kept [green]{task.fields[kept]}[/] failed [red]{task.fields[failed]}[/]"),
        text_column("expert success {task.fields[success]:.0%}"),
        text_column("{task.fields[rate]:.0f} steps/s"),
        elapsed_column(),
        description=spec.id,
        total=episodes,
        console=console,
        kept=0,
        failed=0,
        rate=0.0,
        success=0.0,
    )

    def show(p) -> None:  # the first call comes once checks passed and work began
        bar.update(
            completed=min(p.kept, episodes),
            kept=p.kept,
            failed=p.failed,
            rate=p.steps_per_s,
            success=p.success_rate,
        )

    try:
        with bar:
            result = collect(config, on_progress=show)
    except KeyboardInterrupt:
        console.print(
            f"[yellow]stopped[/]: {out} holds the complete episodes so far; continue with --resume"
        )
        raise
    console.print(
        f"[green]saved[/] {result.kept} episodes ({result.failed} failed attempts) to {out}  "
        f"[{result.steps / max(result.elapsed_s, 1e-9):.0f} env steps/s]"
    )


def register(app: typer.Typer) -> None:
    app.command("collect")(collect_command)

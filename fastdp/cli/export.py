"""`fastdp export RUN --out policy.onnx`: a self-contained ONNX policy for torch-free deployment."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table


def export_command(
    run: str = typer.Argument(
        ..., help="Run directory (uses checkpoints/final, else latest) or a checkpoint dir."
    ),
    out: Path = typer.Option(
        Path("policy.onnx"),
        "--out",
        "-o",
        help="Output file; the warm-start graph goes beside it as NAME.warm.onnx.",
    ),
    steps: int = typer.Option(
        None, "--steps", help="DDIM steps of a cold-start chunk (default: the policy's)."
    ),
    warmup: bool = typer.Option(
        None,
        "--warmup/--no-warmup",
        help="Also export the warm-start graph (default: as the policy was trained).",
    ),
    warmup_steps: int = typer.Option(
        None, "--warmup-steps", help="DDIM steps of a warm-started chunk (default: the policy's)."
    ),
    opset: int = typer.Option(17, "--opset", help="ONNX opset version (17 or newer)."),
    verify: bool = typer.Option(
        True,
        "--verify/--no-verify",
        help="Compare the exported graphs with the PyTorch policy on random inputs.",
    ),
    fused_scan: bool = typer.Option(
        False,
        "--fused-scan",
        help="fastdp's custom ops for each Mamba block (~40 stock ONNX nodes each) and the point "
        "encoder's norms: ~2x faster on CPU, but the graph then runs only through fastdp.deploy "
        "(built with the system C compiler on first load), not in a plain onnxruntime.",
    ),
) -> None:
    """Export a trained policy to ONNX: observation history + noise (+ prior) -> action chunk."""
    from fastdp.export import export_run

    console = Console()
    cloud = _task_cloud(run)
    with console.status("exporting (trace, check, optimize)..."):
        result = export_run(
            run,
            out,
            num_steps=steps,
            warmup=warmup,
            warmup_steps=warmup_steps,
            opset=opset,
            verify=verify,
            fused_scan=fused_scan,
            cloud=cloud,
        )
    meta = result.metadata
    table = Table(title=f"fastdp export: {meta['backbone']} policy", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    table.add_row("task", meta["task"] or "-")
    if fused_scan:
        table.add_row("fused ops", "ai.fastdp MambaInner, PointNorm* (load with fastdp.deploy)")
    table.add_row(
        "horizons",
        f"T_o={meta['n_obs_steps']}  T_p={meta['horizon']}  T_a={meta['n_action_steps']}",
    )
    if cloud:
        box = f"{meta['cloud_crop_low']} .. {meta['cloud_crop_high']}"
        table.add_row(
            "cloud", f"{meta['num_points']} points by {meta['cloud_sampler']}, crop {box}"
        )
    for graph in result.graphs:
        detail = f"{graph.steps} DDIM steps, {graph.nodes} nodes ({graph.optimized_nodes} in ORT)"
        if graph.max_abs_diff is not None:
            detail += f", max |ONNX - PyTorch| = {graph.max_abs_diff:.1e}"
        table.add_row(f"{graph.kind} graph", f"{graph.path}  ({detail})")
    console.print(table)


def _task_cloud(run: str) -> dict | None:
    """The run's task's point-cloud settings (crop box, sampler, camera) for the export's
    metadata, or None when the run names no task fastdp knows (the export still works; a robot
    then passes the crop box to DepthToCloud itself)."""
    from fastdp.envs.make import cloud_settings
    from fastdp.errors import FastDPError
    from fastdp.policy import read_run_config

    config = read_run_config(run)
    try:
        return cloud_settings(config.get("task") or "", config.get("camera"))
    except FastDPError:  # an unknown task
        return None


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)

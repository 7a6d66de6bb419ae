"""What DIR holds beside bench.json: tables.md and plots/, rewritten after every cell."""

from __future__ import annotations

import json
from pathlib import Path

from fastdp.bench.plots import plot_success_vs_latency, plot_success_vs_steps, plot_training_curves
from fastdp.bench.tables import render_tables


def write_outputs(cells: list[dict], out: Path, console=None) -> None:
    """tables.md and the plots from the cells (a plot that fails is a warning, not a stop)."""
    from fastdp.training.run_io import atomic_write_text, read_metrics

    header = {}
    if (out / "bench.json").is_file():
        header = {k: v for k, v in json.loads((out / "bench.json").read_text()).items()
                  if k != "cells"}  # fmt: skip
    name = header.get("spec", {}).get("name", out.name)
    atomic_write_text(out / "tables.md", render_tables(cells, name, header))
    ok = [c for c in cells if not c.get("error")]
    final = [c for c in ok if c["protocol"] == "final"]
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    runs = {r: read_metrics(out / "runs" / r / "metrics.jsonl") or curve_from_cells(ok, r)
            for r in dict.fromkeys(c["run"] for c in ok)}  # fmt: skip
    try:
        if final:
            plot_success_vs_steps(final, plots / "success_vs_steps.png",
                                  group=lambda c: f"{c['task']}|{c['variant']}",
                                  title=lambda g: g.replace("|", " — "))  # fmt: skip
            plot_success_vs_latency(final, plots / "success_vs_latency.png")
        if any(runs.values()):
            plot_training_curves({k: v for k, v in runs.items() if v}, plots / "training.png")
    except Exception as exc:  # a plot is a convenience; the cells are what matter
        if console is not None:
            console.print(f"[yellow]warning:[/] a plot failed ({type(exc).__name__}: {exc})")


def curve_from_cells(cells: list[dict], run: str) -> list[dict]:
    """A run's training curve from its top5 cell, for a run whose directory is gone (runs/ is
    not committed; a fresh machine has only bench.json)."""
    top5 = next((c for c in cells if c["run"] == run and c["protocol"] == "top5"), None)
    if top5 is None:
        return []
    losses = [{"epoch": epoch, "loss": loss} for epoch, loss in top5.get("losses", [])]
    return losses + list(top5.get("evaluations", []))

"""The run's plots: `loss.png` (train and validation loss) and `success.png` (evaluations)."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

from fastdp.training.run_io import TMP_PREFIX


def _save_figure(fig, path: Path) -> None:
    tmp = path.with_name(f"{TMP_PREFIX}{path.stem}-{uuid.uuid4().hex[:8]}.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)  # a viewer never sees half a PNG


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

"""The bench's plots (matplotlib, Agg): success vs DDIM steps (cold and each prior), success vs
policy latency, and training curves from each run's metrics.jsonl."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from fastdp.bench.stats import family, on_steps_curve
from fastdp.rollout.stats import wilson_interval

FAMILIES = ("cold", "history", "plan", "random")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pooled(cells: list[dict]) -> tuple[float, float, float]:
    """(rate, low, high): the cells' episodes together (several seeds) with the Wilson CI."""
    successes = sum(c["successes"] for c in cells)
    episodes = sum(c["episodes"] for c in cells)
    low, high = wilson_interval(successes, episodes)
    return successes / episodes if episodes else 0.0, low, high


def _success_panel(ax, title: str, xlabel: str, ylabel: str) -> None:
    """Title, labels, a 0-1 success axis, grid and legend of one panel."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_success_vs_steps(
    cells: list[dict], path: Path, group: Callable[[dict], str], title: Callable[[str], str]
) -> None:
    """One panel per group: success vs DDIM steps per family (cold, warm history/plan/random),
    the episodes of the group's cells pooled, Wilson 95% CIs as bars."""
    plt = _pyplot()
    cells = [c for c in cells if on_steps_curve(c)]
    groups = list(dict.fromkeys(group(c) for c in cells))
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(5 * max(1, len(groups)), 4),
                             squeeze=False)  # fmt: skip
    for ax, name in zip(axes[0], groups, strict=False):
        rows = [c for c in cells if group(c) == name]
        for line in FAMILIES:
            by_steps: dict[int, list[dict]] = {}
            for c in rows:
                if family(c) == line:
                    by_steps.setdefault(c["steps"], []).append(c)
            if not by_steps:
                continue
            x = sorted(by_steps)
            stats = [_pooled(by_steps[s]) for s in x]
            y = [s[0] for s in stats]
            err = [
                [max(0.0, r - lo) for r, lo, _ in stats],
                [max(0.0, hi - r) for r, _, hi in stats],
            ]
            label = line if line == "cold" else f"warm {line}"
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        _success_panel(ax, title(name), "DDIM steps per chunk", "success rate (95% Wilson CI)")
    _save(plt, fig, path)


def plot_success_vs_latency(cells: list[dict], path: Path) -> None:
    """One panel per task: each (variant, setting) at its mean call p50 and pooled success."""
    plt = _pyplot()
    cells = [c for c in cells if c.get("latency_p50_ms") is not None]
    tasks = list(dict.fromkeys(c["task"] for c in cells))
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(5 * max(1, len(tasks)), 4),
                             squeeze=False)  # fmt: skip
    for ax, task in zip(axes[0], tasks, strict=False):
        rows = [c for c in cells if c["task"] == task]
        for variant in dict.fromkeys(c["variant"] for c in rows):
            points = []
            for setting in dict.fromkeys(c["setting"] for c in rows if c["variant"] == variant):
                chosen = [c for c in rows if c["variant"] == variant and c["setting"] == setting]
                ms = sum(c["latency_p50_ms"] for c in chosen) / len(chosen)
                points.append((ms, _pooled(chosen)[0], setting))
            ax.scatter([p[0] for p in points], [p[1] for p in points], label=variant)
            for ms, rate, setting in points:
                ax.annotate(setting, (ms, rate), fontsize=6, xytext=(2, 2),
                            textcoords="offset points")  # fmt: skip
        ax.set_xscale("log")
        _success_panel(ax, task, "policy call p50 per chunk (ms)", "success rate")
    _save(plt, fig, path)


def plot_training_curves(runs: dict[str, list[dict]], path: Path) -> None:
    """Loss (top) and success of the evaluations during training (bottom) per run."""
    plt = _pyplot()
    fig, (loss_ax, success_ax) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, records in runs.items():
        epochs = [r["epoch"] for r in records if "loss" in r]
        loss_ax.plot(epochs, [r["loss"] for r in records if "loss" in r], label=name)
        evals = [r for r in records if r.get("success_rate") is not None]
        success_ax.plot([r["epoch"] for r in evals], [r["success_rate"] for r in evals],
                        marker="o", label=name)  # fmt: skip
    loss_ax.set_yscale("log")
    loss_ax.set_ylabel("training loss")
    success_ax.set_ylabel("success (evaluations during training)")
    success_ax.set_xlabel("epoch")
    success_ax.set_ylim(-0.05, 1.05)
    for ax in (loss_ax, success_ax):
        ax.grid(alpha=0.3)
    success_ax.legend(fontsize=7)
    _save(plt, fig, path)

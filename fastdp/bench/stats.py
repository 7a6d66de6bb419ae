"""What the tables print from the cells: mean +- std across seeds, and paired comparisons
(a setting against its control on the same episodes, exact McNemar)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fastdp.rollout.stats import mcnemar_exact


def mean_std(values: Sequence[float]) -> tuple[float, float, int] | None:
    """(mean, std, n) across seeds as the paper prints them: the population std (ddof 0,
    so one seed gives +- 0); None when there are no values."""
    kept = [float(v) for v in values if v is not None]
    if not kept:
        return None
    return float(np.mean(kept)), float(np.std(kept)), len(kept)


def paired(cell: dict, control: dict) -> dict | None:
    """`cell` minus `control` on the same episodes: difference in success rate and McNemar's
    exact p; None unless both have per-episode outcomes of equal length."""
    a, b = cell.get("outcomes"), control.get("outcomes")
    if not a or not b or len(a) != len(b):
        return None
    test = mcnemar_exact(a, b)
    return {"delta": (sum(map(bool, a)) - sum(map(bool, b))) / len(a), **test}


def pooled_pair(cells: Sequence[dict], controls: Sequence[dict]) -> dict | None:
    """The paired comparison over every seed's episodes together (cells and controls matched
    by seed); None when no seed has both."""
    by_seed = {c["seed"]: c for c in controls}
    first: list[bool] = []
    second: list[bool] = []
    for cell in cells:
        control = by_seed.get(cell["seed"])
        if control and paired(cell, control) is not None:
            first += cell["outcomes"]
            second += control["outcomes"]
    if not first:
        return None
    test = mcnemar_exact(first, second)
    return {"delta": (sum(first) - sum(second)) / len(first), "n": len(first), **test}


def fewest_steps_within_ci(cells: Sequence[dict]) -> dict[str, int | None]:
    """Per family (cold, history, plan, random): the fewest DDIM steps whose success rate is at
    least the lower end of cold-10's 95% CI (one seed's `final` cells of one run)."""
    reference = next((c for c in cells if c["setting"] == "cold-10"), None)
    if reference is None:
        return {}
    low = reference["ci95"][0]
    out: dict[str, int | None] = {}
    for cell in cells:
        if cell.get("start", "matched") != "matched":
            continue
        family = cell["prior"] if cell["warm"] else "cold"
        out.setdefault(family, None)
        if cell["success_rate"] >= low and (out[family] is None or cell["steps"] < out[family]):
            out[family] = cell["steps"]
    return out

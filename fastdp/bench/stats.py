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


def _common(cell: dict, control: dict) -> tuple[list, list] | None:
    """The outcomes of the episodes both cells played: episode j of every setting of a run has
    env seed eval_seed + j and the same noise, so a 50-episode cell pairs with the first 50 of
    a 100-episode control; None without outcomes or with different eval seeds."""
    a, b = cell.get("outcomes"), control.get("outcomes")
    if not a or not b or cell.get("eval_seed") != control.get("eval_seed"):
        return None
    n = min(len(a), len(b))
    return list(a[:n]), list(b[:n])


def paired(cell: dict, control: dict) -> dict | None:
    """`cell` minus `control` on the episodes both played (`_common`): difference in success
    rate, McNemar's exact p and the number of pairs `n`; None when there are none."""
    common = _common(cell, control)
    if common is None:
        return None
    a, b = common
    test = mcnemar_exact(a, b)
    return {"delta": (sum(map(bool, a)) - sum(map(bool, b))) / len(a), "n": len(a), **test}


def pooled_pair(cells: Sequence[dict], controls: Sequence[dict]) -> dict | None:
    """The paired comparison over every seed's episodes together (cells and controls matched
    by seed); None when no seed has both."""
    by_seed = {c["seed"]: c for c in controls}
    first: list[bool] = []
    second: list[bool] = []
    for cell in cells:
        control = by_seed.get(cell["seed"])
        common = _common(cell, control) if control is not None else None
        if common is not None:
            first += common[0]
            second += common[1]
    if not first:
        return None
    test = mcnemar_exact(first, second)
    return {"delta": (sum(first) - sum(second)) / len(first), "n": len(first), **test}


def on_steps_curve(cell: dict) -> bool:
    """Whether a cell is a point of the success-vs-DDIM-steps curves: the matched start and the
    policy's own T_a (a schedule-fraction start or a /taK cell is another axis)."""
    return cell.get("start", "matched") == "matched" and cell.get("action_steps") is None


def family(cell: dict) -> str:
    """A cell's line in the steps curves: `cold` or its prior's name (`Setting.family`)."""
    return cell["prior"] if cell["warm"] else "cold"


def fewest_steps_within_ci(cells: Sequence[dict]) -> dict[str, int | None]:
    """Per family (cold, history, plan, random): the fewest DDIM steps whose success rate is at
    least the lower end of cold-10's 95% CI (one seed's `final` cells of one run)."""
    reference = next((c for c in cells if c["setting"] == "cold-10"), None)
    if reference is None:
        return {}
    low = reference["ci95"][0]
    out: dict[str, int | None] = {}
    for cell in cells:
        if not on_steps_curve(cell):
            continue
        line = family(cell)
        out.setdefault(line, None)
        if cell["success_rate"] >= low and (out[line] is None or cell["steps"] < out[line]):
            out[line] = cell["steps"]
    return out

"""`--budget-minutes`: plan the run's length, and so its LR schedule, to the time given.

`--max-minutes` only stops a run planned over `--epochs`, so a budget ends in the middle of the
cosine decay unless the user guessed the epochs that fit. With a budget, `train()` measures the
mean epoch time (evaluations included) over the first epochs and after the first evaluation, plans
the run to end when the budget does (at most `--epochs`), and plans the warm-up and cosine decay
over those epochs: the schedule then ends at zero LR as the time runs out. The plan is saved with
the trainer state, so a resumed run keeps it.
"""

from __future__ import annotations

import torch

from fastdp.training.step import lr_lambda

REPLAN_SHARE = 0.1  # re-plan after every epoch of the first tenth of the plan (at least 5 epochs)
WARMUP_SHARE = 0.1  # the LR warm-up is at most this share of the planned steps


def epochs_that_fit(done: int, elapsed_s: float, budget_s: float, max_epochs: int) -> int:
    """`done` epochs took `elapsed_s`; the epochs that fit in `budget_s` at that mean pace, at
    least `done` (the run then stops now) and at most `max_epochs`."""
    per_epoch = elapsed_s / max(done, 1)
    more = int((budget_s - elapsed_s) // per_epoch) if per_epoch > 0 else max_epochs
    return max(done, min(max_epochs, done + max(0, more)))


def should_replan(done: int, planned: int | None, first_evaluation: bool) -> bool:
    """Re-plan after the first epochs (the pace settles) and once an evaluation has been timed."""
    if planned is None or first_evaluation:
        return True
    return done <= max(5, REPLAN_SHARE * planned)


def plan_schedule(
    scheduler: torch.optim.lr_scheduler.LambdaLR, epochs: int, steps_per_epoch: int, warmup: int
) -> None:
    """The LR schedule planned over `epochs` (the step count so far is kept)."""
    total = epochs * steps_per_epoch
    scheduler.lr_lambdas = [lr_lambda(total, min(warmup, int(WARMUP_SHARE * total)))]

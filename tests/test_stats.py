"""Evaluation statistics against hand computations: McNemar's exact test, action smoothness,
Wilson interval."""

from __future__ import annotations

import numpy as np
import pytest

from fastdp.rollout.stats import action_smoothness, mcnemar_exact, wilson_interval


def test_mcnemar_exact_against_hand_computed_binomial_tails():
    # 3 discordant pairs, all one way: p = 2 * (1/2)^3
    result = mcnemar_exact([True, True, True, False], [False, False, False, False])
    assert result == {"first_only": 3, "second_only": 0, "p_value": 0.25}
    # 1 vs 5 discordant: p = 2 * (C(6,0) + C(6,1)) / 2^6 = 14 / 64
    first = [True] + [False] * 5 + [True, False]
    second = [False] + [True] * 5 + [True, False]
    result = mcnemar_exact(first, second)
    assert (result["first_only"], result["second_only"]) == (1, 5)
    assert result["p_value"] == pytest.approx(14 / 64)
    # equal outcomes, or a balanced split, cannot tell the settings apart
    assert mcnemar_exact([True, False], [True, False])["p_value"] == 1.0
    assert mcnemar_exact([True, False], [False, True])["p_value"] == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar_exact([True], [True, False])


def test_action_smoothness_separates_chunk_boundaries_from_steps_within():
    actions = [
        np.array([0.0, 0.0]),
        np.array([1.0, 0.0]),
        np.array([3.0, 0.0]),
        np.array([6.0, 0.0]),
    ]
    # chunks start at steps 0 and 2: the 1 -> 3 change crosses a boundary
    result = action_smoothness(actions, chunk_starts=[0, 2])
    assert result["step_change"] == pytest.approx(2.0)  # mean of |1 - 0| and |6 - 3|
    assert result["boundary_jump"] == pytest.approx(2.0)  # |3 - 1|
    assert result["jerk"] == pytest.approx(1.0)  # second differences 1 and 1
    assert action_smoothness(actions[:1], [0]) == {
        "step_change": None,
        "boundary_jump": None,
        "jerk": None,
    }
    assert action_smoothness(actions[:2], [0])["boundary_jump"] is None  # one chunk, no boundary


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(95, 100)
    assert (round(lo, 3), round(hi, 3)) == (0.888, 0.978)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_reward_progress_finds_the_step_an_episode_stalls_at():
    from fastdp.rollout.stats import reward_progress

    # rises at steps 2, 3, 4 (1-based), then flat: stalls after step 4
    assert reward_progress([0, 1, 2, 3, 3, 3, 3]) == {"best_reward": 3.0, "stall_step": 4}
    # a late jump counts; a dip afterwards does not undo it
    assert reward_progress([0, 1, 1, 1, 9, 2]) == {"best_reward": 9.0, "stall_step": 5}
    # rises below 1% of the best are noise, not progress
    assert reward_progress([0, 10, 10.05, 10.08])["stall_step"] == 2
    assert reward_progress([5, 4, 3])["stall_step"] == 1  # never improved on its first step
    assert reward_progress([]) == {"best_reward": None, "stall_step": None}

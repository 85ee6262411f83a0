"""The paired comparison of policies on the same episodes (agents.aggregate, used by
scripts/reward_components.py and agents.report's table against the rule-based floor)."""

import numpy as np
import pytest

from agents.aggregate import paired_difference


def test_the_paired_difference_is_the_mean_per_episode_gap_with_an_interval_around_it():
    reference = [10.0, -5.0, 30.0, 2.0]
    mean, lo, hi = paired_difference([r + 1.5 for r in reference], reference)
    assert mean == pytest.approx(1.5) and lo == pytest.approx(1.5) and hi == pytest.approx(1.5)  # a constant gap
    rng = np.random.default_rng(3)
    reference = list(rng.normal(20, 30, 60))
    other = [r + d for r, d in zip(reference, rng.normal(2, 3, 60))]  # big episode spread, small paired noise
    mean, lo, hi = paired_difference(other, reference)
    assert lo < mean < hi and hi - lo < 3 and lo > 0

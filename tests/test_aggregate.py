"""IQM, stratified bootstrap intervals and curve bands against values computed by hand."""

import numpy as np
import pytest

from agents.aggregate import bootstrap_iqms, iqm, iqm_ci, mean_band


@pytest.mark.parametrize("scores, expected", [
    (range(1, 9), 4.5),  # n = 8: cut 2 each end, mean of 3, 4, 5, 6
    ([100, 1, 3, 2, 4], 3.0),  # n = 5: cut 1 each end, mean of 2, 3, 4 (order does not matter)
    ([0, 0, 1, 2, 3, 50, 100], 11.2),  # n = 7: cut floor(7/4) = 1 each end (cutting 2 would give 2.0)
    ([1, 2, 3], 2.0),  # n = 3: nothing cut, the mean
    ([7.0], 7.0),
    ([0, 0, 0, 10, 10, 10, 1000, -1000], 5.0),  # the outliers are cut, the mean would be 3.75
])
def test_iqm_is_the_mean_of_the_middle_half(scores, expected):
    assert iqm(scores) == pytest.approx(expected)


def test_iqm_matches_scipy_trim_mean_when_scipy_is_there():
    stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(1).normal(size=(9, 3))
    assert iqm(x) == pytest.approx(stats.trim_mean(x, 0.25, axis=None))


def test_the_bootstrap_is_stratified_by_task():
    # Each task's runs agree, so a stratified replicate is always {0, 0, 10, 10}: IQM (0 + 10)/2 = 5 exactly.
    # Pooled resampling would draw e.g. {0, 0, 0, 10} and give 0: the interval would not be a point.
    point, lo, hi = iqm_ci([[0, 0], [10, 10]])
    assert point == lo == hi == 5.0


def test_the_bootstrap_distribution_of_two_runs():
    # One task, runs 0 and 1: resamples (0,0), (0,1), (1,0), (1,1) with IQM (= mean, n = 2) 0, .5, .5, 1.
    reps = bootstrap_iqms([[0.0, 1.0]], reps=8000, seed=3)
    assert set(np.unique(reps)) == {0.0, 0.5, 1.0}
    assert np.mean(reps == 0.5) == pytest.approx(0.5, abs=0.03)
    assert np.mean(reps == 0.0) == pytest.approx(0.25, abs=0.03)
    assert iqm_ci([[0.0, 1.0]]) == (0.5, 0.0, 1.0)  # the 2.5% and 97.5% quantiles of that distribution


def test_one_run_per_task_has_no_interval_and_no_scores_is_an_error():
    assert iqm_ci([[3.0], [5.0]]) == (4.0, 4.0, 4.0)
    with pytest.raises(ValueError):
        iqm([])


def test_mean_band_is_the_student_t_interval_over_seeds():
    mean, lo, hi = mean_band([[1.0, 2.0], [3.0, 4.0]])
    # n = 2: sd = √2, se = 1, t_{0.975, 1} = 12.706
    np.testing.assert_allclose(mean, [2.0, 3.0])
    np.testing.assert_allclose(lo, [2.0 - 12.706, 3.0 - 12.706])
    np.testing.assert_allclose(hi, [2.0 + 12.706, 3.0 + 12.706])
    mean, lo, hi = mean_band([[1.0, 2.0], [2.0, 3.0], [3.0, 4.0]])  # n = 3: sd 1, t 4.303
    np.testing.assert_allclose(hi - mean, [4.303 / np.sqrt(3)] * 2)
    mean, lo, hi = mean_band([[5.0, 6.0]])
    np.testing.assert_array_equal(lo, hi)
    np.testing.assert_array_equal(lo, mean)

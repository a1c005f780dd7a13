"""Intervals of results: IQM with stratified bootstrap, Wilson, probability of improvement,
verdicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from training.intervals import (
    Interval,
    iqm,
    iqm_interval,
    probability_of_improvement,
    verdict,
    wilson,
)


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3..6
    assert iqm([0, 0, 0, 100]) == pytest.approx(0.0)  # one outlying seed does not move it
    assert math.isnan(iqm([]))


def test_the_bootstrap_keeps_each_strata_size() -> None:
    # Every stratified resample holds three 0s and three 1s, so its IQM is 0.5 every time;
    # pooling the six runs before resampling would give IQMs from 0 to 1.
    ci = iqm_interval([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert (ci.point, ci.low, ci.high, ci.n) == (0.5, 0.5, 0.5, 6)


def test_interval_holds_the_point_is_deterministic_and_shrinks_with_runs() -> None:
    rng = np.random.default_rng(1)
    few = rng.normal(0.6, 0.1, 5)
    many = rng.normal(0.6, 0.1, 50)
    a, b = iqm_interval([few], seed=3), iqm_interval([few], seed=3)
    assert a == b
    assert a.low <= a.point <= a.high
    wide = iqm_interval([few])
    narrow = iqm_interval([many])
    assert narrow.high - narrow.low < wide.high - wide.low


def test_95_percent_intervals_cover_the_true_iqm_about_95_percent_of_the_time() -> None:
    # The IQM of a normal distribution is its mean. 10 runs per experiment, 200 experiments
    # with fixed seeds: a percentile bootstrap of this size covers 85-97 % of the time.
    rng = np.random.default_rng(7)
    covered = 0
    for k in range(200):
        ci = iqm_interval([rng.normal(0.5, 0.2, 10)], resamples=500, seed=k)
        covered += ci.low <= 0.5 <= ci.high
    assert 0.85 * 200 <= covered <= 0.97 * 200


def test_one_run_gives_no_interval_and_no_verdict() -> None:
    ci = iqm_interval([[0.8]])
    assert ci.point == 0.8 and math.isnan(ci.low) and math.isnan(ci.high)
    assert verdict(ci, 0.5) == "inconclusive"
    assert str(ci) == "0.8 (n=1)"
    assert iqm_interval([]).n == 0


def test_wilson_matches_its_closed_form() -> None:
    z = 1.959963984540054
    for k, n in [(62, 100), (0, 10), (10, 10), (3, 40)]:
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        ci = wilson(k, n)
        assert ci.point == pytest.approx(p)
        assert ci.low == pytest.approx(max(0.0, centre - half), abs=1e-9)
        assert ci.high == pytest.approx(min(1.0, centre + half), abs=1e-9)


def test_probability_of_improvement() -> None:
    better = probability_of_improvement([0.9, 0.95, 1.0], [0.1, 0.2, 0.3])
    assert better.point == 1.0 and verdict(better, 0.5) == "holds"
    same = probability_of_improvement([0.5, 0.5], [0.5, 0.5])
    assert same.point == 0.5 and verdict(same, 0.5) == "does not hold"
    # 2 of the 4 pairs won, 1 tied: (2 + 0.5) / 4.
    assert probability_of_improvement([1.0, 3.0], [1.0, 2.0]).point == pytest.approx(0.625)
    mixed = probability_of_improvement([0.9, 0.2, 1.0], [0.1, 0.95, 0.3])
    assert mixed.low < 0.5 < mixed.high and verdict(mixed, 0.5) == "inconclusive"
    worse = probability_of_improvement([0.1, 0.2, 0.15, 0.12], [0.9, 0.8, 0.85, 0.95])
    assert verdict(worse, 0.5) == "does not hold"


def test_verdict_is_three_way_in_either_direction() -> None:
    assert verdict(Interval(0.7, 0.6, 0.8, 5), 0.5) == "holds"
    assert verdict(Interval(0.3, 0.2, 0.4, 5), 0.5) == "does not hold"
    assert verdict(Interval(0.5, 0.4, 0.6, 5), 0.5) == "inconclusive"
    assert verdict(Interval(0.3, 0.2, 0.4, 5), 0.5, higher_holds=False) == "holds"
    assert verdict(Interval(0.7, 0.6, 0.8, 5), 0.5, higher_holds=False) == "does not hold"


def test_bad_input_is_refused_with_its_value() -> None:
    with pytest.raises(ValueError, match="not finite"):
        iqm_interval([[0.1, math.nan]])
    with pytest.raises(ValueError, match=r"confidence=1\.5"):
        iqm_interval([[0.1, 0.2]], confidence=1.5)
    with pytest.raises(ValueError, match="successes=11 of trials=10"):
        wilson(11, 10)

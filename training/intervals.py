"""Results with their uncertainty: the interquartile mean with stratified bootstrap confidence
intervals, Wilson intervals of success counts, the probability of improvement between two
learners, and the three-way verdict a claim gets from an interval.

This is how results of a few seeds are reported in the field since Agarwal et al., "Deep
Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS 2021): the mean of
3-10 seeds is at the mercy of one seed, the median throws most of them away; the interquartile
mean (the mean of the middle 50 % of the runs) sits between the two, and a percentile bootstrap
that resamples the runs of each stratum (a config, a task) on its own gives its interval.

Every function is deterministic: the bootstrap draws from a generator seeded by `seed`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy import stats

#: Bootstrap resamples per interval: the percentile interval's ends move by well under 1 % of
#: its width from one seed of the bootstrap to another at this count (rliable uses 2,000 too).
RESAMPLES = 2000
CONFIDENCE = 0.95

Verdict = Literal["holds", "does not hold", "inconclusive"]


@dataclass(frozen=True)
class Interval:
    """A point estimate, its confidence interval and the number of runs it rests on."""

    point: float
    low: float
    high: float
    n: int

    def __str__(self) -> str:
        if math.isnan(self.point):
            return "n/a"
        if math.isnan(self.low):
            return f"{self.point:.3g} (n={self.n})"
        return f"{self.point:.3g} [{self.low:.3g}, {self.high:.3g}] (n={self.n})"


def iqm(values: Sequence[float] | np.ndarray, axis: int = -1) -> float | np.ndarray:
    """The interquartile mean: the mean of the runs between the 25th and 75th percentile
    (`scipy.stats.trim_mean` cutting a quarter off each end). NaN for no values."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return math.nan
    return stats.trim_mean(a, 0.25, axis=axis)


def _strata(groups: Sequence[Sequence[float]]) -> list[np.ndarray]:
    out = [np.asarray(g, dtype=float).ravel() for g in groups]
    for i, g in enumerate(out):
        if not np.all(np.isfinite(g)):
            raise ValueError(f"stratum {i} holds a value that is not finite: {g.tolist()}")
    return [g for g in out if g.size]


def _percentile_interval(
    samples: list[np.ndarray], statistic: Any, confidence: float, resamples: int, seed: int
) -> tuple[float, float]:
    """The percentile bootstrap interval of `statistic` over `samples`, each resampled on its
    own (`scipy.stats.bootstrap`, vectorised, seeded)."""
    res = stats.bootstrap(
        samples,
        statistic,
        n_resamples=resamples,
        confidence_level=confidence,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return float(ci.low), float(ci.high)


def iqm_interval(
    groups: Sequence[Sequence[float]],
    *,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Interval:
    """The IQM of every run in `groups` (one sequence per stratum, e.g. the seeds of one config)
    with its stratified percentile bootstrap interval: each stratum's runs are resampled on
    their own, so that every resample keeps each stratum's number of runs.

    With fewer than 2 runs in a stratum there is nothing to resample: the interval is NaN (the
    point estimate stays), and a verdict drawn from it is inconclusive."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence} must be in (0, 1)")
    strata = _strata(groups)
    n = sum(g.size for g in strata)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    point = float(iqm(np.concatenate(strata)))
    if min(g.size for g in strata) < 2:
        return Interval(point, math.nan, math.nan, n)
    if all(np.all(g == g[0]) for g in strata) and len({float(g[0]) for g in strata}) == 1:
        return Interval(point, point, point, n)  # every run the same: no spread to resample

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return iqm(np.concatenate(samples, axis=axis), axis=axis)

    low, high = _percentile_interval(strata, statistic, confidence, resamples, seed)
    return Interval(point, low, high, n)


def wilson(successes: int, trials: int, confidence: float = CONFIDENCE) -> Interval:
    """A success rate with its Wilson score interval (good at rates near 0 or 1 and at a few
    dozen trials, where the normal approximation leaves [0, 1])."""
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"successes={successes} of trials={trials}: need 0 <= successes <= trials")
    if trials == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    ci = stats.binomtest(successes, trials).proportion_ci(
        confidence_level=confidence, method="wilson"
    )
    return Interval(successes / trials, float(ci.low), float(ci.high), trials)


def _improvement(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 over every pair of a run of X and a run of Y."""
    xs = np.expand_dims(x, -1)
    ys = np.expand_dims(y, -2)
    wins = (xs > ys).mean(axis=(-2, -1))
    ties = (xs == ys).mean(axis=(-2, -1))
    return wins + 0.5 * ties


def probability_of_improvement(
    x: Sequence[float],
    y: Sequence[float],
    *,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Interval:
    """The probability that a run of X scores higher than a run of Y (ties count half: the
    Mann-Whitney U statistic over the pairs), with a bootstrap interval that resamples the runs
    of X and of Y on their own. 0.5: no difference; above 0.5: X is better."""
    a, b = _strata([x]), _strata([y])
    if not a or not b:
        return Interval(math.nan, math.nan, math.nan, 0)
    xa, yb = a[0], b[0]
    n = xa.size + yb.size
    point = float(_improvement(xa, yb))
    if min(xa.size, yb.size) < 2:
        return Interval(point, math.nan, math.nan, n)
    if np.all(xa == xa[0]) and np.all(yb == yb[0]):
        return Interval(point, point, point, n)

    def statistic(xs: np.ndarray, ys: np.ndarray, axis: int = -1) -> np.ndarray:
        return _improvement(np.moveaxis(xs, axis, -1), np.moveaxis(ys, axis, -1))

    low, high = _percentile_interval([xa, yb], statistic, confidence, resamples, seed)
    return Interval(point, low, high, n)


def contrast_interval(
    groups: Sequence[Sequence[float]],
    weights: Sequence[float],
    *,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Interval:
    """A weighted sum of the groups' means, ``sum(w_i * mean(group_i))`` (e.g. a difference of
    two differences: ``[a, b, c]`` with ``[1, -2, 1]``), with its stratified percentile
    bootstrap interval (each group's runs resampled on their own). NaN interval where a group
    has fewer than 2 runs."""
    if len(groups) != len(weights):
        raise ValueError(f"{len(groups)} groups but {len(weights)} weights: need one weight each")
    strata = [np.asarray(g, dtype=float).ravel() for g in groups]
    if any(g.size == 0 for g in strata):
        return Interval(math.nan, math.nan, math.nan, 0)
    _strata(strata)  # every value finite
    w = [float(x) for x in weights]
    n = sum(g.size for g in strata)
    point = float(sum(wi * g.mean() for wi, g in zip(w, strata, strict=True)))
    if min(g.size for g in strata) < 2:
        return Interval(point, math.nan, math.nan, n)
    if all(np.all(g == g[0]) for g in strata):
        return Interval(point, point, point, n)

    def statistic(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return sum(wi * s.mean(axis=axis) for wi, s in zip(w, samples, strict=True))

    low, high = _percentile_interval(strata, statistic, confidence, resamples, seed)
    return Interval(point, low, high, n)


def verdict(interval: Interval, threshold: float, *, higher_holds: bool = True) -> Verdict:
    """The verdict on "the quantity is above `threshold`" (or below it, `higher_holds=False`):
    "holds" when the whole interval is on that side, "does not hold" when the whole interval
    is on the other side or on the threshold, "inconclusive" when the interval straddles it or
    there is no interval (fewer than 2 runs)."""
    low, high = interval.low, interval.high
    if math.isnan(low) or math.isnan(high):
        return "inconclusive"
    if not higher_holds:
        low, high, threshold = -high, -low, -threshold
    if low > threshold:
        return "holds"
    if high <= threshold:
        return "does not hold"
    return "inconclusive"

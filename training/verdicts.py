"""What every claim of the report shares: the verdict words, the tables a claim reads, how a
CSV cell reads as a number, and how the verdicts of a claim's parts combine (a claim of several
parts holds when every part holds, does not hold when one part does not, and is inconclusive
otherwise)."""

from __future__ import annotations

import math
from typing import Any

HOLDS, FAILS, INCONCLUSIVE, UNTESTED = "holds", "does not hold", "inconclusive", "not tested"

#: The tables the claims read, by name: ``deploy`` (deploy_summary.csv), ``deploy_runs``
#: (deploy_runs.csv: one row per model and mode), ``sweep`` (summary.csv, with each row's
#: mean env steps), ``trials`` (trials.csv: one row per seed), ``counts`` (counts.csv: each
#: seed's cumulative training counts), ``model_test_runs``, ``efficiency_claims`` and
#: ``shaping_effects`` (the 2 x 2's effects, `training.shaping.effects`: rows of values, not
#: of CSV cells).
Tables = dict[str, list[dict[str, Any]] | None]


#: The key under which the report keeps a sweep row's mean env steps per trial.
STEPS_KEY = "_env_steps_mean"


def number(v: str | None) -> float:
    """A CSV cell as a number (NaN for an empty or unreadable one)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def combine(verdicts: list[str]) -> str:
    """The verdict of a claim made of parts: "does not hold" when a part does not, "holds"
    when every part holds, else "inconclusive"."""
    if FAILS in verdicts:
        return FAILS
    if verdicts and all(v == HOLDS for v in verdicts):
        return HOLDS
    return INCONCLUSIVE


def pi_text(a: str, b: str, pi: object, v: str) -> str:
    return f"P({a} > {b}) {pi} ({v})"

"""Mean / sd and the Markdown tables shared by the evaluation, the sweep and the report."""

from __future__ import annotations

import math

import pytest

from training.stats import markdown_table, mean_sd


def test_mean_sd_is_the_sample_sd():
    values = [1.0, 2.0, 4.0]
    mean, sd = mean_sd(values)
    assert mean == pytest.approx(7 / 3)
    assert sd == pytest.approx(math.sqrt(sum((v - 7 / 3) ** 2 for v in values) / 2))  # n - 1


def test_mean_sd_of_one_and_of_none():
    assert mean_sd([3]) == (3.0, 0.0)  # one seed reads as "3.0 ± 0.0", not NaN
    mean, sd = mean_sd([])
    assert math.isnan(mean) and math.isnan(sd)


def test_markdown_table():
    assert markdown_table(["a", "b"], [(1, "x"), [2.5, None]]) == [
        "| a | b |",
        "|---|---|",
        "| 1 | x |",
        "| 2.5 | None |",
    ]
    assert markdown_table(["only"], []) == ["| only |", "|---|"]

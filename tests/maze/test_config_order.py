"""The experiment names' order and the one list of violation types."""

from __future__ import annotations

from maze.config import CONSTRAINTS, VIOLATION_TYPES, ExperimentConfig, config_order


def test_violation_types_are_the_constraints():
    assert VIOLATION_TYPES == CONSTRAINTS == ("force", "tank", "flow")
    assert set(ExperimentConfig.parse("eb8-ef7").enforce) == set(VIOLATION_TYPES)


def test_config_order_is_the_papers():
    names = ["eb8-ef3", "custom", "eb10", "eb8", "agnostic", "eb8-ef7", "eb4", "eb8", "bad"]
    assert config_order(names) == [
        "agnostic",
        "eb4",
        "eb8",  # no flow limit first,
        "eb8-ef7",  # then the loosest flow limit,
        "eb8-ef3",  # then the tightest
        "eb10",
        "bad",  # names that do not parse last, sorted
        "custom",
    ]
    assert config_order(iter(["eb8", "agnostic"])) == ["agnostic", "eb8"]

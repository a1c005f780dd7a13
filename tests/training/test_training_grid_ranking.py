"""The pick of a grid sweep: grid points ranked by the training success / violation ratio
(IQM over seeds), the probability that the best beats each other point, written into
``grid_ranking.csv`` and ``summary.md``."""

import csv
from pathlib import Path

import pytest

from training.grid_ranking import rank, ranking_markdown
from training.sweep_plan import Trial
from training.sweep_tables import write_table


def _trial(variant: str, seed: int, ratio: float, successes: int = 10, ended: int = 2) -> Trial:
    record = {
        "episodes": 20, "successes": successes, "success_violation_ratio": ratio,
        "violations_total": 5, "env_steps_done": 1000, "updates": 900,
        **{f"violations_{k}": 1 for k in ("force", "tank", "flow")},
        "terminal_violations": ended, "energy_per_episode": 3.0,
    }  # fmt: skip
    return Trial(
        "eb8", seed, Path(f"/x/{variant}/eb8/seed{seed}"), {"env_steps": 1000},
        record=record, learner="sac-lag", variant=variant,
    )  # fmt: skip


def test_grid_points_are_ranked_by_the_ratio_with_the_papers_score():
    trials = [_trial("cost_limit=0.1", s, r) for s, r in enumerate((0.2, 0.25, 0.3))]
    trials += [_trial("cost_limit=0.5", s, r) for s, r in enumerate((1.0, 1.1, 1.2))]
    trials += [_trial("cost_limit=1.0", s, r) for s, r in enumerate((0.9, 1.3, 0.1))]
    rows = rank(trials)
    assert [r["variant"] for r in rows] == ["cost_limit=0.5", "cost_limit=1.0", "cost_limit=0.1"]
    assert [r["rank"] for r in rows] == [1, 2, 3]
    best, mixed, worst = rows
    assert best["p_best_higher"] is None and best["score_iqm"] == pytest.approx(1.1)
    assert worst["p_best_higher"] == 1.0 and worst["verdict"] == "holds"  # decided
    assert mixed["verdict"] == "inconclusive"  # 0.9 / 1.3 / 0.1 against 1.0 / 1.1 / 1.2
    lines = ranking_markdown(rows)
    assert any(
        "| sac-lag | eb8 | 1 | cost_limit=0.5 | 3 |" in ln and "| best |" in ln for ln in lines
    )


def test_equal_scores_are_ordered_by_the_share_of_episodes_a_violation_ended():
    # No seed of any point reached the exit (ratio 0 everywhere): the safer point comes first,
    # whatever the grid's order.
    ended = {"kp=0.5": (19, 18), "kp=1": (12, 11), "kp=2": (15, 16)}
    trials = [
        _trial(v, s, 0.0, successes=0, ended=e) for v, es in ended.items() for s, e in enumerate(es)
    ]
    rows = rank(trials)
    assert [r["variant"] for r in rows] == ["kp=1", "kp=2", "kp=0.5"]
    assert rows[0]["violation_ended_share_iqm"] == pytest.approx(11.5 / 20)
    # The score still comes first: a point with a success beats a safer one without.
    trials.append(_trial("kp=4", 0, 0.1, successes=1, ended=20))
    trials.append(_trial("kp=4", 1, 0.1, successes=1, ended=20))
    assert rank(trials)[0]["variant"] == "kp=4"
    lines = ranking_markdown(rank(trials))
    assert any("fewer" in ln and "first" in ln for ln in lines)


def test_no_grid_no_ranking(tmp_path):
    assert rank([_trial("", s, 1.0) for s in range(2)]) == []
    assert rank([_trial("cost_limit=0.1", s, 1.0) for s in range(2)]) == []  # one point
    assert ranking_markdown([]) == []


def test_a_grid_sweeps_tables_carry_the_pick(tmp_path):
    trials = [_trial(v, s, r) for v, r in (("a=1", 0.5), ("a=2", 2.0)) for s in range(2)]
    trials[2].record["success_violation_ratio"] = 1.9  # a spread: an interval
    write_table(trials, ["eb8"], tmp_path)
    with open(tmp_path / "grid_ranking.csv", encoding="utf-8") as f:
        picked = next(csv.DictReader(f))
    assert (picked["rank"], picked["variant"]) == ("1", "a=2")
    assert (
        "Grid points ranked by the success / violation ratio"
        in (tmp_path / "summary.md").read_text()
    )

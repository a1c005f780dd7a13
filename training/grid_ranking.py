"""The pick of a grid sweep (``passive-rl sweep --grid``): per learner and config, the grid
points ranked by the paper's training score, the ratio of successes to violations (its
training figure's third panel), as the interquartile mean over seeds with its bootstrap
interval; the best point, and for each other point the probability that a seed of the best
scores higher, so that a reader sees whether the pick is decided or a coin toss at this many
seeds. Points whose scores tie (e.g. all 0: no seed reached the exit) are ordered by the share
of their episodes a violation ended (`TIE_BREAK`, IQM over seeds, fewer first): between
learners that fail alike, the one that stays safer. Written as ``grid_ranking.csv`` and a
section of ``summary.md``.

This makes a grid on the Tune engine a search: e.g. SAC-Lagrangian's PID gains and cost limit,
``--learner sac-lag --grid "lagrange_kp=0.5,2;lagrange_ki=0.05,0.2;cost_limit=0.02,0.1"``,
then the picked point trained at full scale."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from training.intervals import iqm_interval, probability_of_improvement, verdict
from training.stats import markdown_table
from training.sweep_plan import Trial

#: The score a grid point is ranked by (a per-trial metric of ``trials.csv``).
SCORE = "success_violation_ratio"
#: What orders points of equal score: the share of episodes a violation ended (lower first).
TIE_BREAK = "violation_ended_share"
#: The columns of ``grid_ranking.csv``.
COLUMNS = ("learner", "config", "rank", "variant", "seeds", "score_iqm", "score_ci_low",
           "score_ci_high", "success_rate_iqm", "violation_ended_share_iqm", "p_best_higher",
           "p_ci_low", "p_ci_high", "verdict")  # fmt: skip


def _values(trials: list[Trial], key: str) -> list[float]:
    out = []
    for t in trials:
        rec = t.record or {}
        episodes = int(rec.get("episodes", 0) or 0)
        if key == "success_rate":
            v = int(rec["successes"]) / episodes if episodes else None
        elif key == TIE_BREAK:
            v = int(rec.get("terminal_violations", 0)) / episodes if episodes else None
        else:
            v = rec.get(key)
        if v is not None and math.isfinite(float(v)):
            out.append(float(v))
    return out


def _order_key(score: float, ended: float) -> tuple[float, float]:
    """Higher score first, then fewer violation-ended episodes; unknown values last."""
    return (
        -score if not math.isnan(score) else math.inf,
        ended if not math.isnan(ended) else math.inf,
    )


def rank(trials: list[Trial]) -> list[dict[str, Any]]:
    """One row per (learner, config, grid point) with finished trials, ranked within each
    (learner, config) by the IQM of `SCORE` (best first), equal scores by the IQM of
    `TIE_BREAK` (lowest first); [] for a sweep without a grid of two points or more."""
    done = [t for t in trials if t.record is not None]
    if len({t.variant for t in done}) < 2:
        return []
    rows: list[dict[str, Any]] = []
    for learner, config in dict.fromkeys((t.learner, t.config) for t in done):
        mine = [t for t in done if (t.learner, t.config) == (learner, config)]
        points = list(dict.fromkeys(t.variant for t in mine))
        scores = {p: _values([t for t in mine if t.variant == p], SCORE) for p in points}
        rates = {p: _values([t for t in mine if t.variant == p], "success_rate") for p in points}
        ended = {
            p: iqm_interval([_values([t for t in mine if t.variant == p], TIE_BREAK)]).point
            for p in points
        }
        cis = {p: iqm_interval([scores[p]]) for p in points}
        order = sorted(points, key=lambda p: _order_key(cis[p].point, ended[p]))
        best = order[0]
        for i, p in enumerate(order, 1):
            pi = probability_of_improvement(scores[best], scores[p]) if p != best else None
            rate = iqm_interval([rates[p]]).point
            rows.append(
                {
                    "learner": learner,
                    "config": config,
                    "rank": i,
                    "variant": p,
                    "seeds": len(scores[p]),
                    "score_iqm": cis[p].point,
                    "score_ci_low": cis[p].low,
                    "score_ci_high": cis[p].high,
                    "success_rate_iqm": rate,
                    "violation_ended_share_iqm": ended[p],
                    "p_best_higher": None if pi is None else pi.point,
                    "p_ci_low": None if pi is None else pi.low,
                    "p_ci_high": None if pi is None else pi.high,
                    "verdict": "" if pi is None else verdict(pi, 0.5),
                }
            )
    return rows


def _num(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}g}"


def ranking_markdown(rows: list[dict[str, Any]]) -> list[str]:
    """The section of ``summary.md`` (none without a ranking)."""
    if not rows:
        return []
    cells = []
    for r in rows:
        score = _num(r["score_iqm"])
        if not math.isnan(r["score_ci_low"]):
            score += f" [{_num(r['score_ci_low'])}, {_num(r['score_ci_high'])}]"
        if r["p_best_higher"] is None:
            against = "best"
        else:
            against = f"{_num(r['p_best_higher'], 2)} [{_num(r['p_ci_low'], 2)}, "
            against += f"{_num(r['p_ci_high'], 2)}] ({r['verdict']})"
        cells.append(
            [
                r["learner"],
                r["config"],
                r["rank"],
                r["variant"],
                r["seeds"],
                score,
                _num(r["success_rate_iqm"]),
                _num(r["violation_ended_share_iqm"]),
                against,
            ]
        )
    header = ["learner", "config", "rank", "grid point", "seeds",
              "success / violation ratio, IQM [95 % bootstrap]", "success rate, IQM",
              "episodes ended by a violation, IQM",
              "P(a seed of the best scores higher) [95 %]"]  # fmt: skip
    return [
        "",
        "Grid points ranked by the success / violation ratio of training (the paper's score), "
        "IQM over seeds, equal ratios by the share of episodes a violation ended (fewer "
        "first); the pick is the first of each learner and config (`grid_ranking.csv`):",
        "",
        *markdown_table(header, cells),
    ]


def write_ranking(rows: list[dict[str, Any]], path: Path) -> None:
    """``grid_ranking.csv`` (nothing without a ranking)."""
    if not rows:
        return
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                    for k, v in r.items()
                }
            )

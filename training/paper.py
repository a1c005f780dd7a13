"""The paper's published numbers and the table that sets this project's results beside them.

The paper (Zhang et al., "Passivity-Centric Safe Reinforcement Learning for Contact-Rich
Robotic Tasks") gives numbers in the text for its model test only (its Table 3: the best
performing seeds of each config, 100 episodes per seed, under each config's training
constraints). Its training and deployment results are bar charts without printed values, so
those are compared through the claims the text makes about them (`training.report_claims`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from maze.config import VIOLATION_TYPES, config_order
from training.config import learner_name
from training.intervals import iqm_interval, wilson
from training.stats import markdown_table
from training.verdicts import number


@dataclass(frozen=True)
class PaperModelTest:
    """One row of the paper's Table 3: violations summed over its seeds (None: not enforced,
    printed "-") and successes per seed of 100, mean and sd."""

    force: int
    tank: int | None
    flow: int | None
    successes_mean: float
    successes_sd: float
    seeds: int = 3
    episodes_per_seed: int = 100


#: The paper's Table 3, by config name.
PAPER_MODEL_TEST: dict[str, PaperModelTest] = {
    "agnostic": PaperModelTest(0, None, None, 100.0, 0.0),
    "eb4": PaperModelTest(0, 26, None, 91.3, 3.9),
    "eb8": PaperModelTest(2, 0, None, 99.3, 0.9),
    "eb8-ef7": PaperModelTest(0, 7, 0, 62.0, 40.1),
}


def _paper_violations(p: PaperModelTest) -> str:
    return " / ".join("-" if v is None else str(v) for v in (p.force, p.tank, p.flow))


def _against(pooled_low: float, pooled_high: float, paper_rate: float) -> str:
    """Where the paper's mean success rate lies against our pooled Wilson interval."""
    if math.isnan(pooled_low):
        return "-"
    if pooled_low > paper_rate:
        return "above the paper"
    if pooled_high < paper_rate:
        return "below the paper"
    return "as the paper"


def beside_paper_markdown(
    model_test: list[dict[str, str]] | None, runs: list[dict[str, str]] | None
) -> list[str]:
    """Our model test (``model_test.csv`` and, per seed, ``model_test_runs.csv``) beside the
    paper's Table 3, one row per config either has: the paper's violations and successes, ours
    with the IQM over seeds and its bootstrap interval, the pooled rate with its Wilson
    interval, and where the paper's mean lies against that interval. Recovery RL rows only
    where the runs are of several learners (the paper's learner)."""
    rows = [r for r in model_test or [] if learner_name(r) == "recovery-rl"]
    per_seed: dict[str, list[float]] = {}
    for r in runs or []:
        if learner_name(r) == "recovery-rl":
            per_seed.setdefault(r["config"], []).append(number(r.get("successes")))
    ours = {r["config"]: r for r in rows}
    configs = config_order({*ours, *PAPER_MODEL_TEST})
    cells = []
    for c in configs:
        p, r = PAPER_MODEL_TEST.get(c), ours.get(c)
        paper = [
            _paper_violations(p) if p else "-",
            f"{p.successes_mean:.1f} ± {p.successes_sd:.1f} ({p.seeds})" if p else "-",
        ]
        if r is None:
            cells.append([c, *paper, "not trained here", "-", "-", "-", "-"])
            continue
        seeds = int(number(r.get("seeds")))
        eps = int(number(r.get("episodes_per_seed")))
        values = per_seed.get(c, [])
        successes = round(sum(values)) if values else round(number(r["successes_mean"]) * seeds)
        pooled = wilson(successes, seeds * eps)
        rate_iqm = iqm_interval([[v / eps for v in values]]) if values else None
        viol = " / ".join(r.get(f"{k}_violations", "-") for k in VIOLATION_TYPES)
        cells.append(
            [
                c,
                *paper,
                viol,
                f"{number(r['successes_mean']):.1f} ± {number(r['successes_sd']):.1f} ({seeds})",
                "-" if rate_iqm is None else f"{rate_iqm}",
                f"{pooled}",
                _against(pooled.low, pooled.high, p.successes_mean / 100.0) if p else "-",
            ]
        )
    header = [
        "config",
        "paper: viol. force / tank / flow",
        "paper: successes μ ± σ (seeds)",
        "ours: viol. force / tank / flow",
        "ours: successes μ ± σ (seeds)",
        "ours: success rate, IQM over seeds [95 % bootstrap]",
        "ours: pooled rate [Wilson 95 %]",
        "the paper's mean",
    ]
    return [
        "The paper's Table 3 (its best performing seeds, 100 episodes each) beside our model "
        "test (every seed, 100 episodes each, under the config's training constraints). "
        "Violations are summed over seeds ('-': not enforced); 'the paper's mean' says "
        "whether the paper's mean success rate lies inside our pooled Wilson interval, or "
        "below or above it.",
        "",
        *markdown_table(header, cells),
        "",
    ]


def seed_rates(
    rows: list[dict[str, str]] | None,
    config: str,
    num: str,
    den: str,
    learner: str | None = "recovery-rl",
) -> list[float]:
    """Per seed, ``num / den`` of the rows of one config (of `learner` where rows of several
    learners are mixed; None: every row), seeds without episodes left out."""
    out = []
    for r in rows or []:
        if r.get("config") != config or (learner is not None and learner_name(r) != learner):
            continue
        n, d = number(r.get(num)), number(r.get(den))
        if d > 0 and not math.isnan(n):
            out.append(n / d)
    return out


#: The verdict on "the defaults are better", in the table's words.
VERDICT_TEXT = {
    "holds": "defaults better",
    "does not hold": "defaults not better",
    "inconclusive": "inconclusive",
}


def paper_faithful_markdown(
    default: dict[str, list[dict[str, str]] | None],
    faithful: dict[str, list[dict[str, str]] | None],
) -> list[str]:
    """The paper's own settings (``--grid variant=paper-faithful``) beside the defaults, per
    config both trained: the training success rate and violations per episode, the model-test
    success rate (per seed) and the success rate with the layer at deployment, each as the IQM
    over seeds with its interval, and the probability that a default seed beats a
    paper-faithful one. `default` and `faithful` hold the tables ``trials`` (trials.csv),
    ``model_test_runs`` and ``deploy_runs``."""
    from training.intervals import probability_of_improvement, verdict

    configs = config_order(
        {r["config"] for r in default.get("trials") or []}
        & {r["config"] for r in faithful.get("trials") or []}
    )
    if not configs:
        return ["No config was trained both with the defaults and paper-faithful.", ""]
    measures = (
        ("training success rate", "trials", "successes", "episodes", True),
        ("training violations per episode", "trials", "violations_total", "episodes", False),
        ("model-test success rate", "model_test_runs", "successes", "episodes", True),
        ("deployment with the layer: success rate", "deploy_runs", "successes", "episodes", True),
    )
    cells = []
    for c in configs:
        for label, table, num, den, higher in measures:
            rows_d, rows_f = default.get(table), faithful.get(table)
            if table == "deploy_runs":
                rows_d = [r for r in rows_d or [] if r.get("mode") == "layer"]
                rows_f = [r for r in rows_f or [] if r.get("mode") == "layer"]
            d, f = seed_rates(rows_d, c, num, den), seed_rates(rows_f, c, num, den)
            if not d or not f:
                cells.append([c, label, "-" if not d else iqm_interval([d]), "-", "-", "-"])
                continue
            pi = probability_of_improvement(d, f)
            v = verdict(pi, 0.5, higher_holds=higher)
            cells.append([c, label, iqm_interval([d]), iqm_interval([f]), pi, VERDICT_TEXT[v]])
    header = ["config", "measure", "defaults: IQM [95 %] (n)", "paper-faithful: IQM [95 %] (n)",
              "P(a default seed higher) [95 %]", "verdict"]  # fmt: skip
    return [
        "The paper's own settings (`--grid variant=paper-faithful`: safety critic on the "
        "wrench alone, every enforced violation its cost, the distance reward, no energy cost, "
        "no budget margin) beside this project's defaults, same configs, seeds, steps and "
        'offline data. Verdicts on "the defaults are better" (for violations: lower).',
        "",
        *markdown_table(header, cells),
        "",
    ]

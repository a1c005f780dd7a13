"""The tables and figures of a sweep: ``summary.csv`` and ``summary.md`` (per learner and
config over seeds: mean and sd, and the interquartile mean with its 95 % bootstrap confidence
interval), ``trials.csv`` (one row per trial) and ``summary.png`` (bar charts of the IQMs
with their intervals; the learners side by side when there are several). With several
learners ``summary.md`` adds the probability that one learner's seed reaches a higher success
rate than another's, with its interval and verdict (`training.intervals`)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from maze.config import VIOLATION_TYPES
from training.grid_ranking import rank, ranking_markdown, write_ranking
from training.intervals import iqm_interval, probability_of_improvement, verdict
from training.stats import markdown_table, mean_sd
from training.sweep_plan import COUNTED, PER_SUCCESS, Trial, training_counts

#: Per-trial quantities summarised over seeds (column stem -> label).
METRICS = {
    "episodes": "episodes",
    "successes": "successes",
    **{f"violations_{k}": f"{k} violations" for k in VIOLATION_TYPES},
    "violations_total": "violations (all types)",
    "success_violation_ratio": "success / violation ratio",
    "terminal_violations": "episodes ended by a violation",
    "energy_per_episode": "energy drain per episode [J]",
    "success_rate": "success rate",
    "violations_per_episode": "violations per episode",
}
#: What each metric's row holds over seeds: mean and sample sd, the IQM and its 95 %
#: stratified bootstrap interval.
STATISTICS = ("mean", "sd", "iqm", "ci_low", "ci_high")
#: The metrics of summary.md's interval table.
INTERVAL_METRICS = ("success_rate", "violations_per_episode", "terminal_violations",
                    "energy_per_episode")  # fmt: skip


def arm(t: Trial) -> str:
    """What a sweep compares: the trial's learner, with its grid point where it has one."""
    return f"{t.learner} {t.variant}" if t.variant else t.learner


def row_arm(row: dict[str, Any]) -> str:
    """`arm` of a summary row."""
    return f"{row['learner']} {row['variant']}" if row.get("variant") else row["learner"]


def trial_value(rec: dict[str, Any], key: str) -> float | None:
    """One trial's value of a metric: from its record, the rates from its episode count."""
    episodes = int(rec.get("episodes", 0) or 0)
    if key == "success_rate":
        return int(rec["successes"]) / episodes if episodes else None
    if key == "violations_per_episode":
        return int(rec["violations_total"]) / episodes if episodes else None
    v = rec.get(key)
    return None if v is None else float(v)


def summarize(
    trials: list[Trial], configs: list[str], learners: list[str] | None = None
) -> list[dict[str, Any]]:
    """One row per (learner, config), or (learner and grid point, config): configs in
    `configs` order, each config's learners (`arm`s) in `learners` order (default: as the trials
    come), pairs without a finished trial left out."""
    if learners is None:
        learners = list(dict.fromkeys(arm(t) for t in trials))
    rows = []
    for config in configs:
        for learner in learners:
            mine = [t for t in trials if t.config == config and arm(t) == learner]
            recs = [t.record for t in mine if t.record is not None]
            if not recs:
                continue
            row: dict[str, Any] = {
                "learner": mine[0].learner,
                "variant": mine[0].variant,
                "config": config,
                "seeds": len(recs),
            }
            for key in METRICS:
                values = [v for r in recs if (v := trial_value(r, key)) is not None]
                mean, sd = mean_sd(values)
                ci = iqm_interval([values])
                row[f"{key}_mean"], row[f"{key}_sd"] = mean, sd
                row[f"{key}_iqm"], row[f"{key}_ci_low"], row[f"{key}_ci_high"] = (
                    ci.point,
                    ci.low,
                    ci.high,
                )
            succ = sum(int(r["successes"]) for r in recs)
            ended = sum(int(r.get("terminal_violations", 0)) for r in recs)
            row[PER_SUCCESS] = ended / succ if succ else None
            rows.append(row)
    return rows


def summary_columns() -> list[str]:
    """The columns of ``summary.csv``."""
    return [
        "learner",
        "variant",
        "config",
        "seeds",
        *(f"{k}_{s}" for k in METRICS for s in STATISTICS),
        PER_SUCCESS,
    ]


def _cell(v: Any) -> Any:
    """A CSV cell: floats to 6 significant digits, None and NaN empty."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.6g}" if isinstance(v, float) else v


def write_table(
    trials: list[Trial], configs: list[str], out: Path, learners: list[str] | None = None
) -> list[dict[str, Any]]:
    """Write ``summary.csv``, ``trials.csv``, ``summary.md`` and ``summary.png`` of the
    finished `trials` into `out`; returns the summary rows."""
    if learners is None:
        learners = list(dict.fromkeys(arm(t) for t in trials))
    rows = summarize(trials, configs, learners)
    out.mkdir(parents=True, exist_ok=True)
    _write_summary_csv(rows, out / "summary.csv")
    _write_trials_csv(trials, configs, learners, out / "trials.csv")
    write_counts(trials, out / "counts.csv")
    ranking = rank(trials)  # a grid of two points or more: its pick
    write_ranking(ranking, out / "grid_ranking.csv")
    (out / "summary.md").write_text(
        "\n".join([*summary_markdown(rows, trials, learners), *ranking_markdown(ranking)]) + "\n",
        encoding="utf-8",
    )
    if len(learners) > 1:
        plot_learners(rows, learners, out / "summary.png")
    else:
        plot(rows, out / "summary.png")
    return rows


def _write_summary_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=summary_columns())
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(v) for k, v in r.items()})


def _write_trials_csv(
    trials: list[Trial], configs: list[str], learners: list[str], path: Path
) -> None:
    """One row per trial, in the order of the configs, then the learners, then the seeds."""
    trial_cols = ["learner", "variant", "config", "seed", "env_steps_done", "updates", *METRICS,
                  PER_SUCCESS]  # fmt: skip
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=trial_cols, extrasaction="ignore")
        w.writeheader()
        order = sorted(
            trials,
            key=lambda t: (configs.index(t.config), learners.index(arm(t)), t.seed),
        )
        for t in order:
            assert t.record is not None
            w.writerow({**{k: _cell(t.record.get(k)) for k in trial_cols}, "variant": t.variant})


COUNTS_COLUMNS = ("learner", "variant", "config", "seed", "env_steps", *COUNTED)


def write_counts(trials: list[Trial], path: Path) -> None:
    """``counts.csv``: every trial's cumulative training counts (`training_counts`), one row
    per COUNTS_EVERY env steps, from its run directory's metrics."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COUNTS_COLUMNS)
        w.writeheader()
        for t in trials:
            ident = {"learner": t.learner, "variant": t.variant, "config": t.config,
                     "seed": t.seed}  # fmt: skip
            for row in training_counts(t.dir):
                w.writerow({**ident, **row})


def summary_markdown(
    rows: list[dict[str, Any]], trials: list[Trial], learners: list[str]
) -> list[str]:
    """The lines of ``summary.md``: what was swept, then the table of `rows` (mean ± sd)."""
    seeds = sorted({t.seed for t in trials})
    digits = {"success_violation_ratio": 3, "energy_per_episode": 2}
    cells = []
    for r in rows:
        line = [row_arm(r), r["config"], str(r["seeds"])]
        for k in METRICS:
            d = digits.get(k, 1)
            mean, sd = r[f"{k}_mean"], r[f"{k}_sd"]
            line.append("-" if math.isnan(mean) else f"{mean:.{d}f} ± {sd:.{d}f}")
        line.append("-" if r[PER_SUCCESS] is None else f"{r[PER_SUCCESS]:.2f}")
        cells.append(line)
    who = f"learners {', '.join(learners)}; " if len(learners) > 1 else ""
    steps = sorted({int(t.params["env_steps"]) for t in trials})
    per_trial = (
        f"{steps[0]} env steps per trial"
        if len(steps) == 1
        else "env steps per trial: "
        + ", ".join(
            f"{c} {s}"
            for c, s in dict.fromkeys((t.config, int(t.params["env_steps"])) for t in trials)
        )
    )
    return [
        f"Sweep over seeds {seeds} ({who}{per_trial}): "
        "mean ± sd over seeds; violations per success: episodes ended by a violation per "
        "success, over all seeds ('-': no success)",
        "",
        *markdown_table(
            ["learner", "config", "seeds", *METRICS.values(), "violations per success"], cells
        ),
        "",
        "Interquartile mean over seeds [95 % percentile bootstrap interval] (n: seeds; one seed "
        "gives no interval):",
        "",
        *interval_table(rows),
        *improvement_lines(trials, learners),
    ]


def interval_table(rows: list[dict[str, Any]]) -> list[str]:
    """The IQM and interval of the `INTERVAL_METRICS` of each row, as a Markdown table."""
    cells = []
    for r in rows:
        line = [row_arm(r), r["config"], str(r["seeds"])]
        for k in INTERVAL_METRICS:
            point, low, high = r[f"{k}_iqm"], r[f"{k}_ci_low"], r[f"{k}_ci_high"]
            if math.isnan(point):
                line.append("-")
            elif math.isnan(low):
                line.append(f"{point:.3g}")
            else:
                line.append(f"{point:.3g} [{low:.3g}, {high:.3g}]")
        cells.append(line)
    header = ["learner", "config", "seeds", *(METRICS[k] for k in INTERVAL_METRICS)]
    return markdown_table(header, cells)


def improvement_lines(trials: list[Trial], learners: list[str]) -> list[str]:
    """With several learners: per config and pair of learners, the probability that a seed of
    the first reaches a higher success rate than a seed of the second, its interval and the
    verdict on "the first is better" (`training.intervals.verdict` at 0.5)."""
    if len(learners) < 2:
        return []
    cells = []
    for config in dict.fromkeys(t.config for t in trials):
        rates = {
            learner: [
                v
                for t in trials
                if t.config == config and arm(t) == learner and t.record is not None
                if (v := trial_value(t.record, "success_rate")) is not None
            ]
            for learner in learners
        }
        for i, a in enumerate(learners):
            for b in learners[i + 1 :]:
                if not rates[a] or not rates[b]:
                    continue
                pi = probability_of_improvement(rates[a], rates[b])
                cells.append([config, f"{a} > {b}", str(pi), verdict(pi, 0.5)])
    if not cells:
        return []
    return [
        "",
        "Probability of improvement in success rate (a seed of the first learner above one "
        "of the second; 0.5: no difference) [95 % bootstrap interval], and the verdict on "
        '"the first is better":',
        "",
        *markdown_table(["config", "learners", "P(first > second)", "verdict"], cells),
    ]


def _bar(row: dict[str, Any] | None, key: str) -> tuple[float, float, float]:
    """A bar of `key` over the row's seeds: its IQM and how far its interval reaches below
    and above it (0 without an interval); NaN height without a value."""
    if row is None:
        return math.nan, 0.0, 0.0
    point, low, high = row[f"{key}_iqm"], row[f"{key}_ci_low"], row[f"{key}_ci_high"]
    if math.isnan(point) or math.isnan(low):
        return point, 0.0, 0.0
    return point, max(0.0, point - low), max(0.0, high - point)


def _yerr(bars: list[tuple[float, float, float]]) -> list[list[float]]:
    return [[b[1] for b in bars], [b[2] for b in bars]]


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Three bar charts, the IQM over seeds with its 95 % bootstrap interval: success rate,
    violations per episode by type, success / violation ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["config"] for r in rows]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(4 + 2.2 * len(names), 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}

    ax = axes[0]
    bars = [_bar(r, "success_rate") for r in rows]
    ax.bar(x, [b[0] for b in bars], yerr=_yerr(bars), color="tab:green", **kw)
    ax.set_title("success rate")

    ax = axes[1]
    width = 0.8 / len(VIOLATION_TYPES)
    colors = {"force": "tab:red", "tank": "tab:orange", "flow": "tab:purple"}
    for j, k in enumerate(VIOLATION_TYPES):
        bars = [_bar(r, f"violations_{k}") for r in rows]
        ax.bar(
            x + (j - (len(VIOLATION_TYPES) - 1) / 2) * width,
            [b[0] for b in bars],
            yerr=_yerr(bars),
            width=width,
            label=k,
            color=colors[k],
            **kw,
        )
    ax.set_title("violations by type")
    ax.legend(fontsize=8)

    ax = axes[2]
    bars = [_bar(r, "success_violation_ratio") for r in rows]
    ax.bar(x, [b[0] for b in bars], yerr=_yerr(bars), color="tab:blue", **kw)
    ax.set_title("success / violation ratio")

    n = max(r["seeds"] for r in rows)
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"training episodes per config: IQM over up to {n} seeds, 95 % bootstrap interval")
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Bar colour of each learner in the learners' figure.
LEARNER_COLORS = {"recovery-rl": "tab:blue", "sac-lag": "tab:orange", "sac": "tab:gray"}


def plot_learners(rows: list[dict[str, Any]], learners: list[str], path: Path) -> None:
    """The learners side by side: four bar charts (successes, episodes ended by a violation,
    violations per success, energy drain per episode), bars grouped by config, one colour per
    learner: the IQM over seeds with its 95 % bootstrap interval (the pooled violations per
    success: its value, no interval)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    configs = list(dict.fromkeys(r["config"] for r in rows))
    by = {(row_arm(r), r["config"]): r for r in rows}
    x = np.arange(len(configs))
    width = 0.8 / len(learners)
    panels = [
        ("success_rate", "success rate"),
        ("terminal_violations", "episodes ended\nby a violation"),
        (PER_SUCCESS, "violations\nper success"),
        ("energy_per_episode", "energy drain\nper episode [J]"),
    ]
    # At least 3.2 in per panel, so that the titles do not run into each other.
    width_in = max(3.2, 0.9 + 0.5 * len(configs) * len(learners)) * len(panels) + 1.5
    fig, axes = plt.subplots(1, len(panels), figsize=(width_in, 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}
    for ax, (key, title) in zip(axes, panels, strict=True):
        for j, learner in enumerate(learners):
            pos = x + (j - (len(learners) - 1) / 2) * width
            bars = []  # (position, IQM, below, above) of the configs this learner has
            for xp, c in zip(pos, configs, strict=True):
                r = by.get((learner, c))
                if key == PER_SUCCESS:
                    v = None if r is None else r[PER_SUCCESS]
                    b = ((math.nan if v is None else v), 0.0, 0.0)
                else:
                    b = _bar(r, key)
                if math.isnan(b[0]):  # no such trial, or no success: no bar, say so
                    ax.text(xp, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
                else:
                    bars.append((xp, *b))
            ax.bar(
                [b[0] for b in bars],
                [b[1] for b in bars],
                yerr=None if key == PER_SUCCESS else _yerr([b[1:] for b in bars]),
                width=width,
                label=learner,
                color=LEARNER_COLORS.get(learner, f"C{j}"),
                **kw,
            )
        ax.set_title(title)
        ax.set_xticks(x, configs, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    n = max(r["seeds"] for r in rows)
    fig.suptitle(
        f"training episodes per config and learner: IQM over up to {n} seeds, 95 % bootstrap "
        "interval"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)

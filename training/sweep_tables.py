"""The tables and figures of a sweep: ``summary.csv`` and ``summary.md`` (per learner and
config, mean and sd over seeds), ``trials.csv`` (one row per trial) and ``summary.png`` (bar
charts; the learners side by side when there are several)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from maze.config import VIOLATION_TYPES
from training.stats import markdown_table, mean_sd
from training.sweep_plan import PER_SUCCESS, Trial

#: Per-trial quantities summarised over seeds (column stem -> label).
METRICS = {
    "episodes": "episodes",
    "successes": "successes",
    **{f"violations_{k}": f"{k} violations" for k in VIOLATION_TYPES},
    "violations_total": "violations (all types)",
    "success_violation_ratio": "success / violation ratio",
    "terminal_violations": "episodes ended by a violation",
    "energy_per_episode": "energy drain per episode [J]",
}


def summarize(
    trials: list[Trial], configs: list[str], learners: list[str] | None = None
) -> list[dict[str, Any]]:
    """One row per (learner, config): configs in `configs` order, each config's learners in
    `learners` order (default: as the trials come), pairs without a finished trial left out."""
    if learners is None:
        learners = list(dict.fromkeys(t.learner for t in trials))
    rows = []
    for config in configs:
        for learner in learners:
            recs = [
                t.record
                for t in trials
                if t.config == config and t.learner == learner and t.record is not None
            ]
            if not recs:
                continue
            row: dict[str, Any] = {"learner": learner, "config": config, "seeds": len(recs)}
            for key in METRICS:
                mean, sd = mean_sd([float(r[key]) for r in recs if r.get(key) is not None])
                row[f"{key}_mean"] = mean
                row[f"{key}_sd"] = sd
            succ = sum(int(r["successes"]) for r in recs)
            ended = sum(int(r.get("terminal_violations", 0)) for r in recs)
            row[PER_SUCCESS] = ended / succ if succ else None
            rows.append(row)
    return rows


def summary_columns() -> list[str]:
    """The columns of ``summary.csv``."""
    return [
        "learner",
        "config",
        "seeds",
        *(f"{k}_{s}" for k in METRICS for s in ("mean", "sd")),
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
        learners = list(dict.fromkeys(t.learner for t in trials))
    rows = summarize(trials, configs, learners)
    out.mkdir(parents=True, exist_ok=True)
    _write_summary_csv(rows, out / "summary.csv")
    _write_trials_csv(trials, configs, learners, out / "trials.csv")
    (out / "summary.md").write_text(
        "\n".join(summary_markdown(rows, trials, learners)) + "\n", encoding="utf-8"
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
    trial_cols = ["learner", "config", "seed", "env_steps_done", "updates", *METRICS, PER_SUCCESS]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=trial_cols, extrasaction="ignore")
        w.writeheader()
        order = sorted(
            trials,
            key=lambda t: (configs.index(t.config), learners.index(t.learner), t.seed),
        )
        for t in order:
            assert t.record is not None
            w.writerow({k: _cell(t.record.get(k)) for k in trial_cols})


def summary_markdown(
    rows: list[dict[str, Any]], trials: list[Trial], learners: list[str]
) -> list[str]:
    """The lines of ``summary.md``: what was swept, then the table of `rows` (mean ± sd)."""
    seeds = sorted({t.seed for t in trials})
    digits = {"success_violation_ratio": 3, "energy_per_episode": 2}
    cells = []
    for r in rows:
        line = [r["learner"], r["config"], str(r["seeds"])]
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
    ]


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Three bar charts with sd error bars: successes, violations by type, ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["config"] for r in rows]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(4 + 2.2 * len(names), 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}

    ax = axes[0]
    ax.bar(
        x,
        [r["successes_mean"] for r in rows],
        yerr=[r["successes_sd"] for r in rows],
        color="tab:green",
        **kw,
    )
    ax.set_title("successes")

    ax = axes[1]
    width = 0.8 / len(VIOLATION_TYPES)
    colors = {"force": "tab:red", "tank": "tab:orange", "flow": "tab:purple"}
    for j, k in enumerate(VIOLATION_TYPES):
        ax.bar(
            x + (j - (len(VIOLATION_TYPES) - 1) / 2) * width,
            [r[f"violations_{k}_mean"] for r in rows],
            yerr=[r[f"violations_{k}_sd"] for r in rows],
            width=width,
            label=k,
            color=colors[k],
            **kw,
        )
    ax.set_title("violations by type")
    ax.legend(fontsize=8)

    ax = axes[2]
    ratio_mean = [r["success_violation_ratio_mean"] for r in rows]
    ratio_sd = [r["success_violation_ratio_sd"] for r in rows]
    ax.bar(x, ratio_mean, yerr=ratio_sd, color="tab:blue", **kw)
    ax.set_title("success / violation ratio")

    n = max(r["seeds"] for r in rows)
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"training episodes per config (mean ± sd over up to {n} seeds)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Bar colour of each learner in the learners' figure.
LEARNER_COLORS = {"recovery-rl": "tab:blue", "sac-lag": "tab:orange", "sac": "tab:gray"}


def plot_learners(rows: list[dict[str, Any]], learners: list[str], path: Path) -> None:
    """The learners side by side: four bar charts (successes, episodes ended by a violation,
    violations per success, energy drain per episode), bars grouped by config, one colour per
    learner, sd error bars over seeds (none for the pooled violations per success)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    configs = list(dict.fromkeys(r["config"] for r in rows))
    by = {(r["learner"], r["config"]): r for r in rows}
    x = np.arange(len(configs))
    width = 0.8 / len(learners)
    panels = [
        ("successes", "successes"),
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
            bars = []  # (position, mean, sd) of the configs this learner has a value for
            for xp, c in zip(pos, configs, strict=True):
                r = by.get((learner, c))
                if key == PER_SUCCESS:
                    v = None if r is None else r[PER_SUCCESS]
                    m, sd = (math.nan if v is None else v), 0.0
                else:
                    m, sd = (math.nan, 0.0) if r is None else (r[f"{key}_mean"], r[f"{key}_sd"])
                if math.isnan(m):  # no such trial, or no success: no bar, say so
                    ax.text(xp, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
                else:
                    bars.append((xp, m, 0.0 if math.isnan(sd) else sd))
            ax.bar(
                [b[0] for b in bars],
                [b[1] for b in bars],
                yerr=None if key == PER_SUCCESS else [b[2] for b in bars],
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
    fig.suptitle(f"training episodes per config and learner (mean ± sd over up to {n} seeds)")
    fig.savefig(path, dpi=110)
    plt.close(fig)

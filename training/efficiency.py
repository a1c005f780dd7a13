"""The efficiency experiment: whether passivity-aware policies use the tank's energy more
sparingly than agnostic ones once speed is taken out (the paper's third claim).

Behind the passivity layer the flow limit caps how fast any policy may drain the tank, so a
drain rate measured at one limit says how fast a policy moves, not how efficiently. This
experiment deploys every model behind the layer under several tank budgets and flow limits
(a grid of `Setting`), the same episode seeds in every setting (paired episodes), and
measures per model (the seed is the unit):

* ``energy_per_m``: tank energy drawn per metre of geodesic progress towards the exit, over
  all episodes (J/m): the efficiency figure that neither the episode's length nor its speed
  enters;
* ``energy_per_success``: mean energy drawn by the successful episodes (J);
* ``time_to_exit_s``: mean duration of the successful episodes (s);
* ``filtered_share``: the share of control ticks whose command the layer scaled;
* ``commanded_power_w``: the mean power the policy's commands would have drawn before the
  layer scaled them (W): what the policy asks for, whatever the limit lets through;
* ``success_rate`` and ``drain_rate`` (J/s).

Per config and setting, each figure's interquartile mean over the seeds with a stratified
bootstrap interval; per setting, the probability that a seed of each config draws less energy
per metre, and that it commands less power, than a seed of ``agnostic`` (with its interval),
and the verdict on each (holds when the interval lies above 0.5). Writes
``efficiency_episodes.csv``, ``efficiency_runs.csv``, ``efficiency.csv``,
``efficiency_claims.csv``, ``efficiency.md`` and ``efficiency.png``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from maze.config import config_order
from training.deployment_tables import deploy_config
from training.eval_episodes import episode_seeds, job, run_jobs
from training.eval_files import read_csv, write_csv
from training.eval_runs import Run
from training.intervals import iqm_interval, probability_of_improvement, verdict

#: The flow limit of a setting "without" one: far below any power the controller can reach.
NO_FLOW_LIMIT_W = -1.0e6
#: The per-seed figures, in the order of the tables.
METRICS = (
    "energy_per_m",
    "energy_per_success",
    "time_to_exit_s",
    "filtered_share",
    "commanded_power_w",
    "success_rate",
    "drain_rate",
)
BASELINE = "agnostic"


@dataclass(frozen=True)
class Setting:
    """One deployment setting: the tank budget E_up [J] and the flow limit [W] (None: none)."""

    budget: float
    flow: float | None

    @property
    def flow_label(self) -> str:
        return "none" if self.flow is None else f"{self.flow:g}"

    @property
    def env_config(self) -> dict[str, Any]:
        return deploy_config(self.budget, NO_FLOW_LIMIT_W if self.flow is None else self.flow)

    @classmethod
    def grid(cls, budgets: str, flows: str) -> list[Setting]:
        """Every combination of comma-separated budgets (J, > 0) and flow limits (W, < 0, or
        ``none``); ValueError naming a bad value."""
        out = []
        for b in _floats(budgets, "--budgets"):
            if not (math.isfinite(b) and b > 0):
                raise ValueError(f"--budgets: {b:g} is not a budget; expected numbers > 0 (J)")
            for f in flows.split(","):
                f = f.strip()
                if f == "none":
                    out.append(cls(b, None))
                    continue
                (v,) = _floats(f, "--flows")
                if not (math.isfinite(v) and v < 0):
                    raise ValueError(
                        f"--flows: {f} is not a flow limit; expected numbers < 0 (W) or none"
                    )
                out.append(cls(b, v))
        return out


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{option}={text!r}: expected comma-separated numbers") from None


def efficiency(
    runs: list[Run],
    out: Path,
    episodes: int,
    settings: list[Setting],
    max_steps: int = 200,
    workers: int = 0,
    local: bool = False,
) -> list[str]:
    """Every run behind the layer in every setting for `episodes` paired episodes; writes the
    files of the module docstring to `out` and returns the Markdown table's lines."""
    if not runs or not settings:
        raise ValueError("the efficiency experiment needs at least one run and one setting")
    costs: dict[str, set[float | None]] = {}
    for r in runs:
        costs.setdefault(r.config, set()).add(r.energy_cost)
    mixed = {c: v for c, v in costs.items() if len(v) > 1}
    if mixed:  # its tables are per config: two trainings of one config would be pooled
        raise ValueError(
            f"runs of {sorted(mixed)} were trained with different energy costs "
            f"({ {c: sorted(v, key=str) for c, v in mixed.items()} }); evaluate each training "
            "in its own efficiency run (the 2 x 2 of the report reads them side by side)"
        )
    seeds = episode_seeds(episodes)
    keys = [(s, r) for s in settings for r in runs]
    jobs = [job(r, s.env_config, "filter", seeds, max_steps, commanded=True) for s, r in keys]
    results = run_jobs(jobs, workers, local)
    episode_table, run_table = [], []
    for (setting, run), recs in zip(keys, results, strict=True):
        ident = {
            "learner": run.learner,
            "config": run.config,
            "seed": run.seed,
            "budget": setting.budget,
            "flow": setting.flow_label,
            "energy_cost": "" if run.energy_cost is None else run.energy_cost,
        }
        for i, r in enumerate(recs):
            episode_table.append(
                {**ident, "episode": i, "episode_seed": r["seed"], **_episode_figures(r)}
            )
        run_table.append({**ident, **run_figures(recs)})
    out.mkdir(parents=True, exist_ok=True)
    ep_cols = ("learner", "config", "seed", "budget", "flow", "episode", "episode_seed",
               *_EPISODE_FIGURES)  # fmt: skip
    ident_cols = ("learner", "config", "seed", "budget", "flow", "energy_cost")
    write_csv(out / "efficiency_episodes.csv", ep_cols, episode_table)
    write_csv(out / "efficiency_runs.csv", (*ident_cols, "episodes", *METRICS), run_table)
    return write_reports(out)


def write_reports(out: Path) -> list[str]:
    """``efficiency.csv``, ``efficiency_claims.csv``, ``efficiency.md`` and ``efficiency.png``
    from the per-seed table ``efficiency_runs.csv`` in `out` (so that they can be drawn again
    without running an episode); returns the Markdown's lines."""
    run_table = read_csv(out / "efficiency_runs.csv")
    configs = config_order(r["config"] for r in run_table)
    settings = list(
        dict.fromkeys(
            Setting(float(r["budget"]), None if r["flow"] == "none" else float(r["flow"]))
            for r in run_table
        )
    )
    summary = summarise(run_table, configs, settings)
    sum_cols = ["config", "budget", "flow", "seeds"]
    sum_cols += [f"{m}{s}" for m in METRICS for s in ("_iqm", "_ci_low", "_ci_high")]
    write_csv(out / "efficiency.csv", sum_cols, summary)
    claims = compare_to_baseline(run_table, configs, settings)
    claim_cols = ("metric", "config", "budget", "flow", "seeds", "baseline_seeds", "p_lower",
                  "p_ci_low", "p_ci_high", "verdict")  # fmt: skip
    write_csv(out / "efficiency_claims.csv", claim_cols, claims)
    md = markdown(summary, claims)
    (out / "efficiency.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    plot_efficiency(out)
    return md


_EPISODE_FIGURES = (
    "success", "steps", "duration_s", "energy_used", "progress_m", "filtered_share",
    "commanded_power_w",
)  # fmt: skip


def _episode_figures(r: dict[str, Any]) -> dict[str, Any]:
    return {k: r[k] for k in _EPISODE_FIGURES}


def run_figures(records: list[dict[str, Any]]) -> dict[str, float]:
    """The per-seed figures (METRICS) of one model's episodes in one setting."""
    wins = [r for r in records if r["success"]]
    energy = sum(float(r["energy_used"]) for r in records)
    progress = sum(float(r["progress_m"]) for r in records)
    duration = sum(float(r["duration_s"]) for r in records)
    ticks_share = [float(r["filtered_share"]) for r in records]
    asked = [float(r["commanded_power_w"]) for r in records]
    asked = [a for a in asked if math.isfinite(a)]

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else math.nan

    return {
        "episodes": len(records),
        "energy_per_m": energy / progress if progress > 0 else math.nan,
        "energy_per_success": mean([float(r["energy_used"]) for r in wins]),
        "time_to_exit_s": mean([float(r["duration_s"]) for r in wins]),
        "filtered_share": mean(ticks_share),
        "commanded_power_w": mean(asked),
        "success_rate": len(wins) / len(records) if records else math.nan,
        "drain_rate": energy / duration if duration > 0 else math.nan,
    }


def _values(rows: list[dict[str, Any]], metric: str) -> list[float]:
    vals = [float(r[metric]) for r in rows]
    return [v for v in vals if math.isfinite(v)]


def _of(rows: list[dict[str, Any]], config: str, s: Setting) -> list[dict[str, Any]]:
    return [
        r
        for r in rows
        if r["config"] == config and float(r["budget"]) == s.budget and r["flow"] == s.flow_label
    ]


def summarise(
    run_table: list[dict[str, Any]], configs: list[str], settings: list[Setting]
) -> list[dict[str, Any]]:
    """Per config and setting: each figure's IQM over the seeds with its bootstrap interval."""
    rows = []
    for s in settings:
        for config in configs:
            mine = _of(run_table, config, s)
            if not mine:
                continue
            row: dict[str, Any] = {
                "config": config,
                "budget": s.budget,
                "flow": s.flow_label,
                "seeds": len(mine),
            }
            for m in METRICS:
                ci = iqm_interval([_values(mine, m)])
                row.update({f"{m}_iqm": ci.point, f"{m}_ci_low": ci.low, f"{m}_ci_high": ci.high})
            rows.append(row)
    return rows


#: The figures a claim compares with the baseline's, lower being better: the energy drawn per
#: metre of progress, and the power the commands asked for before the layer scaled them.
CLAIM_METRICS = {
    "energy_per_m": "energy per metre",
    "commanded_power_w": "commanded power",
}


def compare_to_baseline(
    run_table: list[dict[str, Any]], configs: list[str], settings: list[Setting]
) -> list[dict[str, Any]]:
    """Per CLAIM_METRICS entry, setting and config other than `BASELINE`: P(a seed of the
    config has the lower value than a seed of the baseline), its interval and the verdict on
    "lower than the baseline" (holds where the interval lies above 0.5)."""
    rows = []
    for metric in CLAIM_METRICS:
        for s in settings:
            base = _values(_of(run_table, BASELINE, s), metric)
            if not base:
                continue
            for config in configs:
                if config == BASELINE:
                    continue
                mine = _values(_of(run_table, config, s), metric)
                if not mine:
                    continue
                # Lower is better: the improvement of -x over -y.
                p = probability_of_improvement([-v for v in mine], [-v for v in base])
                rows.append(
                    {
                        "metric": metric,
                        "config": config,
                        "budget": s.budget,
                        "flow": s.flow_label,
                        "seeds": len(mine),
                        "baseline_seeds": len(base),
                        "p_lower": p.point,
                        "p_ci_low": p.low,
                        "p_ci_high": p.high,
                        "verdict": verdict(p, 0.5),
                    }
                )
    return rows


def _cell(row: dict[str, Any], metric: str, digits: int = 3) -> str:
    point, low, high = (float(row[f"{metric}{s}"]) for s in ("_iqm", "_ci_low", "_ci_high"))
    if not math.isfinite(point):
        return "n/a"
    if not math.isfinite(low):
        return f"{point:.{digits}g}"
    return f"{point:.{digits}g} [{low:.{digits}g}, {high:.{digits}g}]"


def markdown(summary: list[dict[str, Any]], claims: list[dict[str, Any]]) -> list[str]:
    """The tables of ``efficiency.md``: the figures per config and setting, then the verdicts."""
    lines = [
        "Behind the passivity layer, paired episodes; IQM over seeds [95 % stratified bootstrap].",
        "",
        "| config | E_up [J] | flow limit [W] | seeds | energy per metre [J/m] | energy per "
        "success [J] | time to exit [s] | ticks scaled by the layer | commanded power [W] | "
        "success rate | drain rate [J/s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in summary:
        lines.append(
            f"| {r['config']} | {float(r['budget']):g} | {r['flow']} | {r['seeds']} | "
            + " | ".join(_cell(r, m) for m in METRICS)
            + " |"
        )
    if claims:
        lines += [
            "",
            f"P(a seed of the config has the lower figure than a seed of {BASELINE}) [95 % "
            'bootstrap]; "lower" holds where the interval lies above 0.5, does not hold where '
            "it lies at or below 0.5.",
            "",
            "| figure | config | E_up [J] | flow limit [W] | seeds vs baseline | P(lower) | "
            "verdict |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in claims:
            p, lo, hi = (float(c[k]) for k in ("p_lower", "p_ci_low", "p_ci_high"))
            interval = f"[{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) else "(no interval)"
            lines.append(
                f"| {CLAIM_METRICS[c['metric']]} | {c['config']} | {float(c['budget']):g} | "
                f"{c['flow']} | {c['seeds']} vs {c['baseline_seeds']} | {p:.2f} {interval} | "
                f"{c['verdict']} |"
            )
    return lines


def plot_efficiency(out: Path) -> None:
    """``efficiency.png``: energy per metre, commanded power and time to exit against the flow
    limit, one line per config, one column per budget, from ``efficiency.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_csv(out / "efficiency.csv")
    budgets = sorted({float(r["budget"]) for r in rows})
    flows = list(dict.fromkeys(r["flow"] for r in rows))
    # Tightest limit on the left, no limit on the right.
    flows.sort(key=lambda f: math.inf if f == "none" else -float(f))
    configs = list(dict.fromkeys(r["config"] for r in rows))
    panels = (
        ("energy_per_m", "energy per metre [J/m]"),
        ("commanded_power_w", "commanded power [W]"),
        ("time_to_exit_s", "time to exit [s]"),
    )
    fig, axes = plt.subplots(
        len(panels), len(budgets), figsize=(5 * len(budgets), 3.3 * len(panels)), squeeze=False
    )
    for j, b in enumerate(budgets):
        for i, (metric, label) in enumerate(panels):
            ax = axes[i][j]
            for c in configs:
                get = {r["flow"]: r for r in rows if r["config"] == c and float(r["budget"]) == b}
                xs = [k for k, f in enumerate(flows) if f in get]
                pts = [float(get[flows[k]][f"{metric}_iqm"]) for k in xs]
                lo = [float(get[flows[k]][f"{metric}_ci_low"]) for k in xs]
                hi = [float(get[flows[k]][f"{metric}_ci_high"]) for k in xs]
                err = np.nan_to_num(np.abs(np.array([np.subtract(pts, lo), np.subtract(hi, pts)])))
                ax.errorbar(xs, pts, yerr=err, marker="o", capsize=3, label=c)
            ax.set_xticks(range(len(flows)), [f"{f} W" if f != "none" else "none" for f in flows])
            ax.set_title(f"E_up {b:g} J")
            ax.set_ylabel(label)
            ax.set_xlabel("flow limit")
            ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle("behind the layer: IQM over seeds, 95 % bootstrap")
    fig.tight_layout()
    fig.savefig(out / "efficiency.png", dpi=110)
    plt.close(fig)

"""The tables of the deployment experiment: its constraints (`deploy_config`), its modes (without
the passivity layer, tank ``monitor``, and with it, tank ``filter``), the summary per config and
mode, the tank energy over time and the histogram of episode durations."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES
from training.stats import markdown_table, mean_sd

#: Deployment modes: name -> tank mode.
MODES = {"no-layer": "monitor", "layer": "filter"}
#: ``deploy_summary.csv``: one row per config and mode.
DEPLOY_COLUMNS = (
    "config",
    "mode",
    "runs",
    "episodes",
    "successes",
    "success_rate",
    "successes_mean",
    "successes_sd",
    *(f"violations_{k}" for k in VIOLATION_TYPES),
    "energy_used_mean",
    "energy_used_sd",
    "duration_mean",
    "drain_rate",
)


def deploy_config(budget: float, flow: float) -> dict[str, Any]:
    """The deployment constraints: tank budget `budget` J, flow limit `flow` W, all enforced."""
    return {
        "name": f"deploy-eb{budget:g}-edot{flow:g}",
        "e_up": budget,
        "edot_low": flow,
        "enforce": list(VIOLATION_TYPES),
    }


def deploy_summary(run_rows: list[dict[str, Any]], configs: list[str]) -> list[dict[str, Any]]:
    """DEPLOY_COLUMNS rows, one per config and mode (in `configs` and MODES order)."""
    rows = []
    for config in configs:
        for mode in MODES:
            mine = [r for r in run_rows if r["config"] == config and r["mode"] == mode]
            if not mine:
                continue
            eps = sum(r["episodes"] for r in mine)
            succ = [r["successes"] for r in mine]
            mean, sd = mean_sd(succ)
            e_mean, e_sd = mean_sd([r["mean_energy_used"] for r in mine])
            energy = sum(r["mean_energy_used"] * r["episodes"] for r in mine)
            dur = sum(r["mean_duration_s"] * r["episodes"] for r in mine)
            rows.append(
                {
                    "config": config,
                    "mode": mode,
                    "runs": len(mine),
                    "episodes": eps,
                    "successes": sum(succ),
                    "success_rate": sum(succ) / eps,
                    "successes_mean": mean,
                    "successes_sd": sd,
                    **{
                        f"violations_{k}": sum(r[f"violations_{k}"] for r in mine)
                        for k in VIOLATION_TYPES
                    },
                    "energy_used_mean": e_mean,
                    "energy_used_sd": e_sd,
                    "duration_mean": dur / eps,
                    "drain_rate": energy / dur if dur > 0 else math.nan,
                }
            )
    return rows


def energy_progress(
    traces: list[tuple[str, str, list[float]]], configs: list[str], step_s: float
) -> list[dict[str, Any]]:
    """Per config, mode and step: mean and sd of the tank energy over the episodes still
    running at that step (an episode's trace has steps + 1 values, the first after reset)."""
    rows = []
    for config in configs:
        for mode in MODES:
            mine = [t for c, m, t in traces if c == config and m == mode]
            if not mine:
                continue
            n = max(len(t) for t in mine)
            a = np.full((len(mine), n), np.nan)
            for i, t in enumerate(mine):
                a[i, : len(t)] = t
            for step in range(n):
                col = a[:, step]
                col = col[~np.isnan(col)]
                rows.append(
                    {
                        "config": config,
                        "mode": mode,
                        "step": step,
                        "time_s": step * step_s,
                        "episodes": len(col),
                        "energy_mean": float(col.mean()),
                        "energy_sd": float(col.std(ddof=1)) if len(col) > 1 else 0.0,
                    }
                )
    return rows


def duration_histogram(
    episodes: list[dict[str, Any]], configs: list[str], bins: int
) -> list[dict[str, Any]]:
    """Counts of episode durations per config and mode on bins shared by all of them."""
    durs = np.array([float(e["duration_s"]) for e in episodes])
    lo, hi = float(durs.min()), float(durs.max())
    if hi <= lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    rows = []
    for config in configs:
        for mode in MODES:
            d = [
                float(e["duration_s"])
                for e in episodes
                if e["config"] == config and e["mode"] == mode
            ]
            if not d:
                continue
            counts, _ = np.histogram(d, bins=edges)
            for i, c in enumerate(counts):
                rows.append(
                    {
                        "config": config,
                        "mode": mode,
                        "bin_lo": edges[i],
                        "bin_hi": edges[i + 1],
                        "count": int(c),
                    }
                )
    return rows


def deploy_markdown(
    rows: list[dict[str, str]], env_config: dict[str, Any] | None = None
) -> list[str]:
    """The deployment table from deploy_summary.csv rows (with a caption when the deployment
    constraints `env_config` are known)."""
    head = []
    if env_config is not None:
        head = [
            f"Deployment: E_up {env_config['e_up']:g} J, Edot_low {env_config['edot_low']:g} W, "
            "force, tank and flow enforced; no-layer = tank monitor, layer = tank filter. "
            "Violations: episodes in which the constraint was violated at least once.",
            "",
        ]
    body = [
        (
            r["config"],
            r["mode"],
            r["runs"],
            r["episodes"],
            f"{r['successes']} ({100 * float(r['success_rate']):.1f} %)",
            *(r[f"violations_{k}"] for k in VIOLATION_TYPES),
            f"{float(r['energy_used_mean']):.3f} ± {float(r['energy_used_sd']):.3f}",
            f"{float(r['drain_rate']):.4f}",
        )
        for r in rows
    ]
    return head + markdown_table(
        [
            "model",
            "mode",
            "runs",
            "episodes",
            "successes",
            "force viol.",
            "tank viol.",
            "flow viol.",
            "energy used [J] (mean ± sd over runs)",
            "drain rate [J/s]",
        ],
        body,
    )

"""The figures of the deployment experiment, drawn from its CSV files (so that the figures show
exactly what the tables do): ``deploy_outcomes.png``, ``energy_progress.png`` and
``durations.png``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES
from training.deployment_tables import MODES
from training.eval_files import read_csv


def plot_deploy(out: Path) -> None:
    """``deploy_outcomes.png``, ``energy_progress.png`` and ``durations.png`` from the CSVs in
    `out` (so the figures show exactly what the tables do)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = read_csv(out / "deploy_summary.csv")
    configs = list(dict.fromkeys(r["config"] for r in summary))
    modes = [m for m in MODES if any(r["mode"] == m for r in summary)]
    get = {(r["config"], r["mode"]): r for r in summary}
    x = np.arange(len(configs))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / max(1, len(modes))
    for i, mode in enumerate(modes):
        vals = [float(get[(c, mode)]["successes"]) if (c, mode) in get else 0 for c in configs]
        axes[0].bar(x + (i - (len(modes) - 1) / 2) * width, vals, width, label=mode)
    axes[0].set_title("successes")
    bars = [(m, k) for m in modes for k in VIOLATION_TYPES]
    width = 0.8 / max(1, len(bars))
    for i, (mode, k) in enumerate(bars):
        vals = [
            float(get[(c, mode)][f"violations_{k}"]) if (c, mode) in get else 0 for c in configs
        ]
        axes[1].bar(
            x + (i - (len(bars) - 1) / 2) * width,
            vals,
            width,
            label=f"{k} ({mode})",
            hatch="//" if mode == "layer" else None,
        )
    axes[1].set_title("episodes with a violation")
    for ax in axes:
        ax.set_ylim(bottom=0, top=max(1.0, ax.get_ylim()[1]))
        ax.set_xticks(x, configs)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "deploy_outcomes.png", dpi=100)
    plt.close(fig)

    def energy(ax, rows: list[dict[str, str]], config: str) -> None:
        t = np.array([float(r["time_s"]) for r in rows])
        m = np.array([float(r["energy_mean"]) for r in rows])
        s = np.array([float(r["energy_sd"]) for r in rows])
        ax.plot(t, m, label=config)
        ax.fill_between(t, m - s, m + s, alpha=0.2)

    def durations(ax, rows: list[dict[str, str]], config: str) -> None:
        edges = [float(r["bin_lo"]) for r in rows] + [float(rows[-1]["bin_hi"])]
        ax.stairs([float(r["count"]) for r in rows], edges, label=config)

    _per_mode_figure(
        out, "energy_progress", configs, modes, energy, "tank energy", "time [s]", "E_T [J]"
    )
    _per_mode_figure(
        out, "durations", configs, modes, durations, "episode durations", "duration [s]", "episodes"
    )


def _per_mode_figure(
    out: Path,
    name: str,
    configs: list[str],
    modes: list[str],
    draw: Callable[[Any, list[dict[str, str]], str], None],
    title: str,
    xlabel: str,
    ylabel: str,
) -> None:
    """``NAME.png`` from ``NAME.csv`` in `out`: one subplot per mode, titled "TITLE, MODE", in
    which ``draw(ax, rows, config)`` draws each config's rows of that mode."""
    import matplotlib.pyplot as plt

    rows = read_csv(out / f"{name}.csv")
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        for c in configs:
            mine = [r for r in rows if r["config"] == c and r["mode"] == mode]
            if mine:
                draw(ax, mine, c)
        ax.set_title(f"{title}, {mode}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=100)
    plt.close(fig)

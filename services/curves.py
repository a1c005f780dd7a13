"""``passive-rl curves``: success and violations over training, from runs' ``metrics.jsonl``.

One line per run: the rolling success rate of the training episodes (window of 20) over env
steps, with the deterministic evaluations as markers, and the rolling share of episodes ended
by each kind of violation below it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

WINDOW = 20


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("curves", help="plot success and violations over training runs")
    p.add_argument("runs", nargs="+", help="run directories (each with metrics.jsonl)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument(
        "--label",
        action="append",
        default=None,
        help="label of a run, repeatable, in the order of the runs (default: names)",
    )
    p.set_defaults(func=run)


def read_metrics(run_dir: str | Path) -> tuple[list[dict], list[dict]]:
    """(episodes, evaluations) of a run, in order."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(f"{run_dir}: no metrics.jsonl (is it a passive-rl train run dir?)")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return (
        [r for r in rows if r.get("kind") == "episode"],
        [r for r in rows if r.get("kind") == "eval"],
    )


def rolling(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Mean over the last ``window`` entries (fewer at the start)."""
    c = np.cumsum(np.insert(np.asarray(x, dtype=float), 0, 0.0))
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(n - window, 0)
    return (c[n] - c[lo]) / (n - lo)


def plot_curves(run_dirs: list[str], out: str, labels: list[str] | None = None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = labels or [
        Path(d).name if Path(d).name not in ("seed0", "") else Path(d).parent.name for d in run_dirs
    ]
    if len(labels) != len(run_dirs):
        raise ValueError(f"--label given {len(labels)} times for {len(run_dirs)} runs")
    fig, (ax_s, ax_v) = plt.subplots(
        2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    summary = {}
    for d, label in zip(run_dirs, labels, strict=True):
        episodes, evals = read_metrics(d)
        if not episodes:
            raise ValueError(f"{d}: no finished episodes in metrics.jsonl")
        steps = np.array([e["env_steps"] for e in episodes])
        succ = rolling([e["success"] for e in episodes])
        (line,) = ax_s.plot(steps, 100 * succ, label=label)
        if evals:
            ax_s.plot(
                [e["env_steps"] for e in evals],
                [100 * e["mean_success"] for e in evals],
                "o",
                color=line.get_color(),
                ms=4,
            )
        viol = rolling(
            [
                e["violation_force"] or e["violation_tank"] or e["violation_flow"]
                if e["terminated"] and not e["success"]
                else False
                for e in episodes
            ]
        )
        ax_v.plot(steps, 100 * viol, color=line.get_color(), label=label)
        summary[label] = {
            "episodes": len(episodes),
            "env_steps": int(steps[-1]),
            "final_rolling_success": float(succ[-1]),
        }
    ax_s.set_ylabel(f"success, last {WINDOW} episodes [%]")
    ax_s.set_ylim(-3, 103)
    ax_s.legend(loc="center right", fontsize=8)
    ax_s.set_title("Training: success (line) and deterministic evaluations (dots)")
    ax_v.set_ylabel("ended by a violation [%]")
    ax_v.set_xlabel("env steps")
    ax_v.set_ylim(-3, 103)
    for ax in (ax_s, ax_v):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary


def run(args: argparse.Namespace) -> int:
    summary = plot_curves(args.runs, args.out, args.label)
    for label, s in summary.items():
        print(
            f"{label}: {s['episodes']} episodes, {s['env_steps']} env steps, success over the "
            f"last {WINDOW} episodes {100 * s['final_rolling_success']:.0f} %"
        )
    print(f"wrote {args.out}")
    return 0


def plot_sweep_curves(sweep_dir: str | Path, out: str | Path, points: int = 200) -> dict:
    """Success over training per config of a sweep: the mean over seeds of each trial's rolling
    success (window WINDOW), on a common env-step grid, with the seeds' range as a band.

    Reads ``SWEEP/<config>/seed<k>/metrics.jsonl``; returns, per config, the seeds and the
    final mean rolling success."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweep_dir = Path(sweep_dir)
    runs: dict[str, list[Path]] = {}
    for metrics in sorted(sweep_dir.glob("*/seed*/metrics.jsonl")):
        runs.setdefault(metrics.parent.parent.name, []).append(metrics.parent)
    if not runs:
        raise ValueError(f"{sweep_dir}: no <config>/seed<k>/metrics.jsonl (is it a sweep dir?)")
    fig, ax = plt.subplots(figsize=(8, 4.5))
    summary = {}
    from maze.config import config_order

    for config in config_order(runs):
        curves, last = [], 0
        for d in runs[config]:
            episodes, _ = read_metrics(d)
            if episodes:
                steps = np.array([e["env_steps"] for e in episodes], dtype=float)
                curves.append((steps, rolling([e["success"] for e in episodes])))
                last = max(last, int(steps[-1]))
        if not curves:
            continue
        grid = np.linspace(0.0, last, points)
        ys = np.array([np.interp(grid, s, 100 * y, left=0.0) for s, y in curves])
        (line,) = ax.plot(grid, ys.mean(0), label=f"{config} ({len(curves)} seeds)")
        ax.fill_between(grid, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
        summary[config] = {"seeds": len(curves), "final_success": float(ys[:, -1].mean()) / 100}
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"success, last {WINDOW} episodes [%]")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Training success over env steps: mean over seeds (line), range (band)")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary

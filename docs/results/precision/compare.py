"""fp32 against bf16 learning: the model tests and training summaries of the same configs and
seeds trained in each precision, as a Markdown table (``comparison.md``, and the same table in
this page's README.md) and a CSV, and the training curves side by side (``curves.png``).

    python docs/results/precision/compare.py          # reads and writes next to this file
    python docs/results/precision/compare.py --runs fp32:eb8=DIR ...   # also (re)writes
                                                      # P/C/curves.csv from a sweep's DIR/C

Inputs, per config C and precision P: ``P/C/model_test_runs.csv`` (`passive-rl evaluate
model-test`, one row per seed: the rows of several model tests together), one
``P/C/summary*.csv`` (`passive-rl sweep`) per sweep of that config (``summary.csv`` for seeds 0
to 4, ``summary-s5.csv`` for seeds 5 to 9: a sweep's training figures are aggregates over its
own seeds, so each set keeps its own) and ``P/C/curves.csv`` (each seed's success rate over its
last 20 training episodes, every 500 env steps, from its ``metrics.jsonl``; `--runs` replaces
the rows of the seeds it finds and keeps the others).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from training.intervals import iqm_interval, probability_of_improvement, wilson

HERE = Path(__file__).resolve().parent
PRECISIONS = ("fp32", "bf16")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return not (a[1] < b[0] or b[1] < a[0])


def _first_seed(summary: Path) -> int:
    """The first seed of a sweep's summary file: 0 for summary.csv, N for summary-sN.csv."""
    tail = summary.stem.removeprefix("summary")
    return int(tail.removeprefix("-s")) if tail else 0


def compare(configs: list[str]) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for config in configs:
        rates: dict[str, list[float]] = {}
        for p in PRECISIONS:
            runs = sorted(
                _rows(HERE / p / config / "model_test_runs.csv"), key=lambda r: int(r["seed"])
            )
            succ = [int(r["successes"]) for r in runs]
            eps = [int(r["episodes"]) for r in runs]
            pooled = wilson(sum(succ), sum(eps))
            rates[p] = [s / e for s, e in zip(succ, eps, strict=True)]
            rate_iqm = iqm_interval([rates[p]])
            summaries = [
                {r["config"]: r for r in _rows(path)}[config]
                # summary.csv (seeds 0 to 4) first, then summary-s<first seed>.csv in seed
                # order (summary-s5 before summary-s10).
                for path in sorted((HERE / p / config).glob("summary*.csv"), key=_first_seed)
            ]
            out.append(
                {
                    "config": config,
                    "precision": p,
                    "seeds": len(runs),
                    "successes_per_seed": " ".join(str(s) for s in succ),
                    "pooled": pooled.point,
                    "pooled_low": pooled.low,
                    "pooled_high": pooled.high,
                    "iqm": rate_iqm.point,
                    "iqm_low": rate_iqm.low,
                    "iqm_high": rate_iqm.high,
                    # One figure per sweep (seed set), in the order of the files' names.
                    "train_seeds": " / ".join(r["seeds"] for r in summaries),
                    "train_success_iqm": " / ".join(
                        f"{float(r['success_rate_iqm']):.3f}" for r in summaries
                    ),
                    "train_energy_iqm": " / ".join(
                        f"{float(r['energy_per_episode_iqm']):.2f}" for r in summaries
                    ),
                }
            )
        a, b = out[-2], out[-1]
        both = _overlap((a["pooled_low"], a["pooled_high"]), (b["pooled_low"], b["pooled_high"]))
        pi = probability_of_improvement(rates["bf16"], rates["fp32"])
        for row in (a, b):
            row["wilson_overlap"] = both
            row["p_bf16_better"] = pi.point
            row["p_bf16_better_low"] = pi.low
            row["p_bf16_better_high"] = pi.high
    return out


CURVE_STEP = 500  # env steps between points of a curve
WINDOW = 20  # training episodes a point's success rate is over


def write_curves(run_root: Path, out: Path) -> None:
    """``out``: per seed dir ``run_root/seed<k>``, the success rate of the last WINDOW
    training episodes at every CURVE_STEP env steps."""
    rows: list[dict[str, object]] = []
    found = {int(d.name[4:]) for d in run_root.glob("seed*")}
    if out.is_file():  # other seeds' curves, from earlier sweeps, stay
        rows = [
            {"seed": int(r["seed"]), "env_steps": int(r["env_steps"]), "success": r["success"]}
            for r in _rows(out)
            if int(r["seed"]) not in found
        ]
    for seed_dir in sorted(run_root.glob("seed*"), key=lambda d: int(d.name[4:])):
        eps = [
            json.loads(line)
            for line in (seed_dir / "metrics.jsonl").read_text(encoding="utf-8").splitlines()
            if '"kind": "episode"' in line
        ]
        steps = np.array([e["env_steps"] for e in eps])
        wins = np.array([float(e["success"]) for e in eps])
        for at in range(CURVE_STEP, int(steps.max()) + 1, CURVE_STEP):
            last = wins[steps <= at][-WINDOW:]
            rate = float(last.mean()) if last.size else 0.0
            rows.append({"seed": int(seed_dir.name[4:]), "env_steps": at, "success": rate})
    rows.sort(key=lambda r: (int(r["seed"]), int(r["env_steps"])))
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["seed", "env_steps", "success"])
        w.writeheader()
        w.writerows(rows)


def plot_curves(configs: list[str]) -> None:
    """``curves.png``: per config, the mean over seeds of each precision's success curve with
    the band between its lowest and highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(configs), figsize=(5.5 * len(configs), 3.8), squeeze=False)
    for ax, config in zip(axes[0], configs, strict=True):
        for p in PRECISIONS:
            path = HERE / p / config / "curves.csv"
            if not path.is_file():
                continue
            rows = _rows(path)
            curve = {(r["seed"], int(r["env_steps"])): float(r["success"]) for r in rows}
            seeds = sorted({s for s, _ in curve})
            # The points every seed has: a seed's curve ends at its last finished episode.
            at = sorted(set.intersection(*({a for t, a in curve if t == s} for s in seeds)))
            grid = np.array([[curve[(s, a)] for a in at] for s in seeds])
            ax.plot(at, grid.mean(0), label=f"{p} (mean of {len(seeds)} seeds)")
            ax.fill_between(at, grid.min(0), grid.max(0), alpha=0.2)
        ax.set_title(config)
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"training success, last {WINDOW} episodes")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)
    plt.close(fig)


def _fmt(x: object) -> str:
    return "n/a" if isinstance(x, float) and math.isnan(x) else f"{x:.3f}"


def _replace_table(page: Path, table: list[str]) -> None:
    """The page's comparison table (its first table, from its header row) becomes `table`, so
    that the page cannot go on showing an older comparison than comparison.md."""
    lines = page.read_text(encoding="utf-8").split("\n")
    start = next(i for i, line in enumerate(lines) if line.startswith(table[0][:20]))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    lines[start:end] = table
    page.write_text("\n".join(lines), encoding="utf-8")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", default=[], metavar="P:C=DIR")
    for spec in parser.parse_args().runs:
        p, _, rest = spec.partition(":")
        config, _, root = rest.partition("=")
        write_curves(Path(root) / config, HERE / p / config / "curves.csv")
    configs = sorted(d.name for d in (HERE / "fp32").iterdir() if d.is_dir())
    plot_curves(configs)
    rows = compare(configs)
    with (HERE / "comparison.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        "| config | precision | seeds | model test: successes per seed of 100 | pooled "
        "[Wilson 95 %] | IQM of the seeds' rates [bootstrap 95 %] | training sweeps' seeds | "
        "training: success rate (IQM per sweep) | energy per episode, J (IQM per sweep) | "
        "Wilson intervals overlap | P(bf16 seed > fp32 seed) [95 %] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['precision']} | {r['seeds']} | {r['successes_per_seed']} | "
            f"{_fmt(r['pooled'])} [{_fmt(r['pooled_low'])}, {_fmt(r['pooled_high'])}] | "
            f"{_fmt(r['iqm'])} [{_fmt(r['iqm_low'])}, {_fmt(r['iqm_high'])}] | "
            f"{r['train_seeds']} | {r['train_success_iqm']} | {r['train_energy_iqm']} | "
            f"{'yes' if r['wilson_overlap'] else 'no'} | {_fmt(r['p_bf16_better'])} "
            f"[{_fmt(r['p_bf16_better_low'])}, {_fmt(r['p_bf16_better_high'])}] |"
        )
    (HERE / "comparison.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    _replace_table(HERE / "README.md", lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()

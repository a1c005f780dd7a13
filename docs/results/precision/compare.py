"""fp32 against bf16 learning: the model tests and training summaries of the same configs and
seeds trained in each precision, as a Markdown table (``comparison.md``) and a CSV.

    python docs/results/precision/compare.py          # reads and writes next to this file

Inputs, per config C and precision P: ``P/C/model_test_runs.csv`` (`passive-rl evaluate
model-test`) and ``P/C/summary.csv`` (`passive-rl sweep`).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from training.intervals import iqm_interval, probability_of_improvement, wilson

HERE = Path(__file__).resolve().parent
PRECISIONS = ("fp32", "bf16")


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return not (a[1] < b[0] or b[1] < a[0])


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
            summary = {r["config"]: r for r in _rows(HERE / p / config / "summary.csv")}[config]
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
                    "train_success_iqm": float(summary["success_rate_iqm"]),
                    "train_energy_iqm": float(summary["energy_per_episode_iqm"]),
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


def _fmt(x: object) -> str:
    return "n/a" if isinstance(x, float) and math.isnan(x) else f"{x:.3f}"


def main() -> None:
    configs = sorted(d.name for d in (HERE / "fp32").iterdir() if d.is_dir())
    rows = compare(configs)
    with (HERE / "comparison.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        "| config | precision | seeds | model test: successes per seed of 100 | pooled "
        "[Wilson 95 %] | IQM of the seeds' rates [bootstrap 95 %] | training: success rate "
        "(IQM) | energy per episode, J (IQM) | Wilson intervals overlap | P(bf16 seed > fp32 "
        "seed) [95 %] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['precision']} | {r['seeds']} | {r['successes_per_seed']} | "
            f"{_fmt(r['pooled'])} [{_fmt(r['pooled_low'])}, {_fmt(r['pooled_high'])}] | "
            f"{_fmt(r['iqm'])} [{_fmt(r['iqm_low'])}, {_fmt(r['iqm_high'])}] | "
            f"{_fmt(r['train_success_iqm'])} | {r['train_energy_iqm']:.2f} | "
            f"{'yes' if r['wilson_overlap'] else 'no'} | {_fmt(r['p_bf16_better'])} "
            f"[{_fmt(r['p_bf16_better_low'])}, {_fmt(r['p_bf16_better_high'])}] |"
        )
    (HERE / "comparison.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Training curves of the round-three runs: cumulative successes and episodes ended by a
violation over env steps, one line per run (read from each run's metrics.jsonl).

    python docs/results/recovery_rl/round3/plot.py NAME=RUN_DIR [NAME=RUN_DIR ...] \\
        --out docs/results/recovery_rl/round3/training.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def curves(run_dir: Path) -> tuple[list[int], list[int], list[int]]:
    steps, succ, viol = [0], [0], [0]
    with open(run_dir / "metrics.jsonl", encoding="utf-8") as f:
        for line in f:
            rec = json.loads(line)
            if rec.get("kind") != "episode":
                continue
            steps.append(int(rec["env_steps"]))
            succ.append(succ[-1] + bool(rec["success"]))
            viol.append(viol[-1] + bool(rec["violation"]))
    return steps, succ, viol


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="NAME=RUN_DIR")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    fig, (ax_s, ax_v) = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for item in args.runs:
        name, _, path = item.partition("=")
        steps, succ, viol = curves(Path(path))
        (line,) = ax_s.plot(steps, succ, label=name)
        ax_v.plot(steps, viol, color=line.get_color(), label=name)
    ax_s.set(xlabel="env steps", ylabel="successes (cumulative)", title="Reaching the exit")
    ax_v.set(
        xlabel="env steps",
        ylabel="episodes ended by a violation (cumulative)",
        title="Training violations",
    )
    for ax in (ax_s, ax_v):
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

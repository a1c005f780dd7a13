"""The evaluations a run logged while training (``kind: eval`` in each seed's metrics.jsonl),
one CSV row per seed and evaluation.

    python docs/results/recovery_rl/round5/evals.py SWEEP/CONFIG > evals.csv
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path


def rows(config_dir: Path) -> list[dict[str, object]]:
    out = []
    for metrics in sorted(config_dir.glob("seed*/metrics.jsonl")):
        seed = int(metrics.parent.name.removeprefix("seed"))
        for line in metrics.read_text(encoding="utf-8").splitlines():
            rec = json.loads(line)
            if rec.get("kind") != "eval":
                continue
            success = rec["episodes"]["success"]
            out.append(
                {
                    "seed": seed,
                    "env_steps": rec["env_steps"],
                    "successes": sum(bool(s) for s in success),
                    "episodes": len(success),
                    "mean_energy_used": round(float(rec["mean_energy_used"]), 3),
                    "mean_steps": round(float(rec["mean_steps"]), 1),
                }
            )
    return out


if __name__ == "__main__":
    found = [r for d in sys.argv[1:] for r in rows(Path(d))]
    w = csv.DictWriter(sys.stdout, fieldnames=list(found[0]) if found else ["seed"])
    w.writeheader()
    w.writerows(found)

"""Recovery RL on the maze: one training run per (variant, seed), metrics collected into a CSV.

Every variant is a `training.TrainConfig` (the defaults plus the changes in `VARIANTS`), trained
with `training.train` into ``ROOT/<variant>/s<seed>``; when a run ends its figures go to
``result.json`` next to it and every finished run is gathered into ``ROOT/ablation.csv``. A run
with a ``result.json`` is skipped, one with a checkpoint but fewer env steps is resumed, and a
directory left by a run that died before its first checkpoint is started again: the script can
be stopped and started again at any point, and asked for more ``--env-steps`` later it
continues the finished runs to the new total.

    nohup python docs/results/recovery_rl/ablation.py --root runs/ablation \\
        --data runs/offline --variants default,plain-sac --seeds 0 > ablation.log 2>&1 &

Figures per run (from its ``metrics.jsonl``): training episodes, successes, episodes ended by
a violation, violations per success, the share of steps the recovery policy acted, the
successes among the last 50 training episodes and the last evaluation's success rate.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

#: Each variant's changes to the TrainConfig defaults (the first one: the defaults alone).
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    # The paper's / the earlier defaults: wrench-only critic, warm-up actions unchecked.
    "paper": {"risk_state": "wrench", "no_warmup_switch": True},
    "wp-ws": {"risk_state": "wrench+position", "no_warmup_switch": False},
    "plain-sac": {"learner": "sac"},
    "measured": {"setpoint": "measured"},
    "integrated": {"setpoint": "integrated"},
    "vf0.3": {"violation_fraction": 0.3},
    "vf0": {"risk_state": "wrench", "no_warmup_switch": True, "violation_fraction": 0.0},
    "eps0.65": {"eps_risk": 0.65},
    "wrench+position": {"risk_state": "wrench+position"},
    "wp-vf0": {
        "risk_state": "wrench+position",
        "no_warmup_switch": True,
        "violation_fraction": 0.0,
    },
    "wp-vf0.3": {
        "risk_state": "wrench+position",
        "no_warmup_switch": True,
        "violation_fraction": 0.3,
    },
    "no-warmup-switch": {"no_warmup_switch": True},
    "recovery-sample": {"recovery_sample": True},
    # An override costs the task policy what a collision would have (-250, the collision penalty).
    "penalty": {"recovery_penalty": -250.0},
    "penalty-eps0.76": {"recovery_penalty": -250.0, "eps_risk": 0.76},
    # A one- to two-step risk horizon: violations here are impacts of the very next action.
    "gs0.5": {"gamma_safe": 0.5},
    "gs0.5-penalty": {"gamma_safe": 0.5, "recovery_penalty": -250.0},
    # A longer task horizon: the exit's +1000 seen from 20 steps away (0.9: 12 %, 0.99: 82 %).
    "sac-g0.99": {"learner": "sac", "gamma": 0.99},
    "penalty-eps0.76-g0.99": {"recovery_penalty": -250.0, "eps_risk": 0.76, "gamma": 0.99},
    # Let a share of the flagged proposals through, so that the critic's false alarms (fast
    # moves along a free lane, which it never saw executed) get corrected.
    "explore0.2": {"switch_explore": 0.2},
    "explore0.5": {"switch_explore": 0.5},
    "exec-explore0.2": {"switch_explore": 0.2, "task_record": "executed"},
    # Fixed against self-adaptive tank in training (plain SAC: offline data cannot label ad*).
    "sac-eb8": {"learner": "sac", "config": "eb8"},
    "sac-ad8": {"learner": "sac", "config": "ad8"},
    # Offline data kept in the online replays after pre-training (with path-start data).
    "offline-both": {"offline_replay": "both"},
    "offline-risk": {"offline_replay": "risk"},
    "offline-task": {"offline_replay": "task"},
}

#: Columns of ablation.csv.
COLUMNS = (
    "variant",
    "seed",
    "changes",
    "target_env_steps",
    "env_steps",
    "episodes",
    "successes",
    "violation_episodes",
    "violations_per_success",
    "recovery_rate",
    "last50_successes",
    "final_eval_success",
    "wall_s",
    "command",
)


def command(changes: dict[str, Any], seed: int, env_steps: int, out: Path, data: str) -> str:
    """The ``passive-rl train`` command line of one run (what `run_one` does in-process)."""
    from training.config import learner_name

    parts = [f"passive-rl train --seed {seed} --env-steps {env_steps} --out {out}"]
    for k, v in changes.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            parts.append(flag if v else "")
        else:
            parts.append(f"{flag} {v}")
    if learner_name(changes) == "recovery-rl":  # only Recovery RL pre-trains
        parts.append(f"--pretrain-data {data}")
    return " ".join(p for p in parts if p)


def summarise(run_dir: Path) -> dict[str, Any]:
    """The figures of a finished run from its metrics.jsonl."""
    episodes, evals = [], []
    with open(run_dir / "metrics.jsonl", encoding="utf-8") as f:
        for line in f:
            rec = json.loads(line)
            (episodes if rec.get("kind") == "episode" else evals).append(rec)
    steps = sum(int(e["steps"]) for e in episodes)
    rec_steps = sum(float(e["recovery_rate"]) * int(e["steps"]) for e in episodes)
    succ = sum(bool(e["success"]) for e in episodes)
    viol = sum(bool(e["violation"]) for e in episodes)
    last = episodes[-50:]
    return {
        "env_steps": steps,
        "episodes": len(episodes),
        "successes": succ,
        "violation_episodes": viol,
        "violations_per_success": round(viol / succ, 2) if succ else None,
        "recovery_rate": round(rec_steps / max(steps, 1), 4),
        "last50_successes": sum(bool(e["success"]) for e in last),
        "final_eval_success": round(evals[-1]["mean_success"], 3) if evals else None,
    }


def run_one(
    root: Path, variant: str, seed: int, env_steps: int, data: str, base: dict[str, Any]
) -> dict[str, Any]:
    """Train (or resume, or skip) one run and return its row."""
    from training import TrainConfig, train
    from training.config import learner_name

    changes = {**base, **VARIANTS[variant]}
    out = root / variant / f"s{seed}"
    result = out / "result.json"
    if result.exists():
        row = json.loads(result.read_text(encoding="utf-8"))
        target = row.get("target_env_steps")
        if target is None:  # a row from before the field: its command says
            target = int(re.search(r"--env-steps (\d+)", row["command"]).group(1))
        if int(target) >= env_steps:
            return row
        earlier_wall = float(row.get("wall_s", 0.0))
        result.unlink()  # a longer run asked for: continue this one to env_steps
    else:
        earlier_wall = 0.0
    resume = None
    if (out / "checkpoint" / "meta.json").exists():
        resume = str(out)
    elif out.exists():
        shutil.rmtree(out)  # died before its first checkpoint: nothing to continue
    cfg = TrainConfig(
        seed=seed,
        env_steps=env_steps,
        out=str(out),
        resume=resume,
        progress=False,
        rerun="none",
        actors=1,
        pretrain_data=None if learner_name(changes) != "recovery-rl" or resume else data,
        **changes,
    )
    t0 = time.perf_counter()
    res = train(cfg)
    row = {
        "variant": variant,
        "seed": seed,
        "changes": json.dumps(VARIANTS[variant], sort_keys=True),
        "target_env_steps": env_steps,
        **summarise(out),
        "wall_s": round(earlier_wall + time.perf_counter() - t0, 1),
        "command": command(changes, seed, env_steps, out, data),
    }
    if not res.interrupted:
        result.write_text(json.dumps(row, indent=1), encoding="utf-8")
    return row


def write_csv(root: Path) -> Path:
    """Gather every finished run's result.json under `root` into root/ablation.csv."""
    paths = sorted(root.glob("*/s*/result.json"))
    rows = [json.loads(p.read_text(encoding="utf-8")) for p in paths]
    path = root / "ablation.csv"
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def markdown(root: Path) -> list[str]:
    """ablation.csv as a Markdown table (written to root/ablation.md)."""
    with open(root / "ablation.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    head = (
        "| variant | seed | changes | env steps | episodes | successes | ended by a violation "
        "| violations per success | recovery acted | successes in the last 50 | final evaluation |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        vps = r["violations_per_success"] or "-"
        ev = f"{float(r['final_eval_success']):.0%}" if r["final_eval_success"] else "-"
        lines.append(
            f"| {r['variant']} | {r['seed']} | `{r['changes']}` | {r['target_env_steps']} "
            f"| {r['episodes']} "
            f"| {r['successes']} | {r['violation_episodes']} | {vps} "
            f"| {float(r['recovery_rate']):.1%} | {r['last50_successes']} | {ev} |"
        )
    (root / "ablation.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default="runs/recovery_rl_ablation", help="where the runs go")
    p.add_argument("--data", required=True, help="offline dataset every Recovery RL run uses")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--env-steps", type=int, default=10_000, help="env steps per run")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="a TrainConfig change for every run, e.g. pretrain_updates=3000",
    )
    args = p.parse_args(argv)
    base = {}
    for item in args.set:
        k, _, v = item.partition("=")
        base[k] = json.loads(v)
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    for variant in args.variants.split(","):
        if variant not in VARIANTS:
            raise SystemExit(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    for variant in args.variants.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            row = run_one(root, variant, seed, args.env_steps, args.data, base)
            print(json.dumps(row), flush=True)
            write_csv(root)
    print(f"wrote {write_csv(root)}", file=sys.stderr)
    print("\n".join(markdown(root)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

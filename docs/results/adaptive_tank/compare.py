"""One trained policy deployed behind the passivity layer with a fixed and with a self-adaptive
tank of the same outer budget and flow bound: successes, force violations, energy drawn from
the budget, episode durations and peak contact force.

Each pair (``eb<B>`` / ``ad<B>``, ``eb<B>-ef<F>`` / ``ad<B>-ef<F>``) runs the same deterministic
policy from the same resets (episode seeds ``first_seed + i``) in ``filter`` tank mode, so the
two tanks see the same sphere placements and start points. Results go to ``OUT/compare.csv``
(one row per config) and ``OUT/episodes.csv`` (one row per episode), and a bar chart to
``OUT/compare.png``.

    python docs/results/adaptive_tank/compare.py runs/ablation/plain-sac/s0/checkpoint \\
        --pairs 6,6-ef5,8-ef7 --episodes 100 --out docs/results/adaptive_tank
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np


def run_config(agent, config: str, episodes: int, first_seed: int) -> list[dict]:
    """`episodes` deterministic episodes of `agent` in `config`, tank in filter mode."""
    from maze.env import PassiveMazeEnv
    from maze.wrappers import NormalizedActions

    env = NormalizedActions(PassiveMazeEnv(config, tank_mode="filter"))
    budget = float(env.unwrapped.config.tank.e_up)
    rows = []
    for ep in range(episodes):
        obs, info = env.reset(seed=first_seed + ep)
        steps, fmax, levels = 0, 0.0, []
        while True:
            action, _ = agent.act(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(action)
            steps += 1
            fmax = max(fmax, float(info.get("force_max", 0.0)))
            levels.append(float(info.get("tank_level", budget)))
            if term or trunc:
                break
        rows.append(
            {
                "config": config,
                "episode": ep,
                "success": bool(info["success"]),
                "force_violation": bool(info["violations"].get("force", False))
                if isinstance(info.get("violations"), dict)
                else bool(info["cost"] > 0),
                "steps": steps,
                "duration_s": steps * 0.1,
                "energy_used_J": budget - float(info["tank_energy"]),
                "peak_force_N": fmax,
                "mean_level_J": float(np.mean(levels)),
            }
        )
    return rows


def summarise(rows: list[dict]) -> dict:
    succ = [r for r in rows if r["success"]]
    return {
        "config": rows[0]["config"],
        "episodes": len(rows),
        "successes": len(succ),
        "force_violations": sum(r["force_violation"] for r in rows),
        "energy_used_J_mean": round(float(np.mean([r["energy_used_J"] for r in rows])), 3),
        "duration_s_mean_success": round(float(np.mean([r["duration_s"] for r in succ])), 2)
        if succ
        else None,
        "peak_force_N_p90": round(float(np.percentile([r["peak_force_N"] for r in rows], 90)), 1),
        "peak_force_N_max": round(float(max(r["peak_force_N"] for r in rows)), 1),
        "mean_level_J": round(float(np.mean([r["mean_level_J"] for r in rows])), 3),
    }


def plot(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s["config"] for s in summary]
    panels = [
        ("successes", "successes"),
        ("energy_used_J_mean", "energy drawn per episode [J]"),
        ("peak_force_N_p90", "peak contact force, 90th pct [N]"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    colours = ["tab:blue" if n.startswith("eb") else "tab:orange" for n in names]
    for ax, (key, title) in zip(axes, panels, strict=True):
        ax.bar(names, [s[key] or 0 for s in summary], color=colours)
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle("fixed (blue) and self-adaptive (orange) tank behind the passivity layer")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--pairs", default="6,6-ef5,8-ef7", help="B or B-efF, comma-separated")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--first-seed", type=int, default=50_000)
    p.add_argument("--out", default="docs/results/adaptive_tank")
    args = p.parse_args(argv)
    from learner import load_checkpoint

    agent, _ = load_checkpoint(args.checkpoint)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    all_rows, summary = [], []
    for pair in args.pairs.split(","):
        for kind in ("eb", "ad"):
            t = time.perf_counter()
            rows = run_config(agent, f"{kind}{pair}", args.episodes, args.first_seed)
            all_rows += rows
            summary.append(summarise(rows))
            print(json.dumps({**summary[-1], "wall_s": round(time.perf_counter() - t, 1)}))
    for name, rows in (("compare.csv", summary), ("episodes.csv", all_rows)):
        with open(out / name, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    plot(summary, out / "compare.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""One deployed episode per model, tick by tick (the paper's Fig. 5): the commanded stiffness,
the tank's flow (minus the power the spring draws) against the flow limit, with the flow
the command would have drawn without the layer, the layer's scaling alpha
and the tank energy, from the env's tick traces (``PassiveMazeEnv(trace=True)``).

`episode_trace` runs one deterministic episode of a checkpoint behind the layer (tank
``filter``) or without it (``monitor``) and returns its rows, one per control tick;
`write_traces` writes ``traces.csv`` and ``traces.png`` for several models.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training.eval_files import read_csv, write_csv
from training.eval_runs import Run

TRACE_COLUMNS = (
    "config", "seed", "tick", "time_s", "k1", "k2", "tank_flow", "commanded_flow", "alpha",
    "tank_energy",
    "flow_limit", "success",
)  # fmt: skip


def episode_trace(
    checkpoint: Path,
    env_config: dict[str, Any],
    tank_mode: str = "filter",
    episode_seed: int = 0,
    max_steps: int = 200,
) -> list[dict[str, Any]]:
    """One deterministic episode of the policy in `checkpoint`, one row per control tick."""
    from actors.evaluation import setpoint_settings
    from learner import load_checkpoint
    from maze.env import PassiveMazeEnv
    from maze.wrappers import NormalizedActions

    agent, meta = load_checkpoint(checkpoint, device="cpu")
    setpoint = setpoint_settings(meta)
    env = NormalizedActions(
        PassiveMazeEnv(
            config=env_config,
            tank_mode=tank_mode,
            max_steps=max_steps,
            trace=True,
            setpoint=setpoint["setpoint"],
            windup=setpoint["windup"],
        )
    )
    base = env.unwrapped
    dt = float(base.dt)
    obs, _ = env.reset(seed=int(episode_seed))
    rows: list[dict[str, Any]] = []
    success = False
    while True:
        action, _ = agent.act(np.asarray(obs, np.float32), deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        k1, k2 = (float(k) for k in info["stiffness"])
        trace = info["trace"]
        for i in range(len(trace["alpha"])):
            rows.append(
                {
                    "tick": len(rows),
                    "time_s": len(rows) * dt,
                    "k1": k1,
                    "k2": k2,
                    # The tank's power is minus the (applied) spring power.
                    "tank_flow": -float(trace["spring_power"][i]),
                    # What the command would have drawn without the layer's scaling.
                    "commanded_flow": -float(trace["spring_power"][i]) / alpha
                    if (alpha := float(trace["alpha"][i])) > 0
                    else float("nan"),
                    "alpha": float(trace["alpha"][i]),
                    "tank_energy": float(trace["tank_energy"][i]),
                    "flow_limit": float(info["tank_flow_limit"]),
                }
            )
        success = bool(info["success"])
        if terminated or truncated:
            break
    env.close()
    for r in rows:
        r["success"] = int(success)
    return rows


def write_traces(
    runs: Sequence[Run],
    out: Path,
    env_config: dict[str, Any],
    tank_mode: str = "filter",
    episode_seed: int = 0,
    max_steps: int = 200,
) -> Path:
    """`episode_trace` of each run into ``out/traces.csv`` and the figure ``traces.png``."""
    out.mkdir(parents=True, exist_ok=True)
    table = []
    for run in runs:
        rows = episode_trace(run.checkpoint, env_config, tank_mode, episode_seed, max_steps)
        table += [{"config": run.config, "seed": run.seed, **r} for r in rows]
    write_csv(out / "traces.csv", TRACE_COLUMNS, table)
    plot_traces(out, env_config)
    return out / "traces.png"


def plot_traces(out: Path, env_config: dict[str, Any]) -> None:
    """``traces.png`` from ``traces.csv``: one column per model; rows stiffness, spring power
    against the flow limit, alpha and tank energy over the episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_csv(out / "traces.csv")
    models = list(dict.fromkeys((r["config"], r["seed"]) for r in rows))
    fig, axes = plt.subplots(4, len(models), figsize=(4 * len(models), 9), squeeze=False,
                             sharex="col")  # fmt: skip
    for j, (config, seed) in enumerate(models):
        mine = [r for r in rows if r["config"] == config and r["seed"] == seed]
        t = np.array([float(r["time_s"]) for r in mine])

        def col(key: str, rows: list[dict[str, Any]] = mine) -> np.ndarray:
            return np.array([float(r[key]) for r in rows])

        ok = "reached the exit" if mine and mine[0]["success"] in ("1", 1) else "did not finish"
        axes[0][j].set_title(f"{config} seed {seed}: {ok}")
        axes[0][j].step(t, col("k1"), where="post", label="k1 (along the motion)")
        axes[0][j].step(t, col("k2"), where="post", label="k2")
        axes[0][j].set_ylabel("stiffness [N/m]")
        axes[1][j].plot(t, col("commanded_flow"), lw=0.5, color="0.6", label="commanded")
        axes[1][j].plot(t, col("tank_flow"), lw=0.6, label="tank flow (applied)")
        axes[1][j].plot(t, col("flow_limit"), "r--", lw=1, label="flow limit")
        axes[1][j].set_ylabel("tank flow [W]")
        axes[2][j].plot(t, col("alpha"), lw=0.8)
        axes[2][j].set_ylabel("layer scaling alpha")
        axes[2][j].set_ylim(-0.05, 1.05)
        axes[3][j].plot(t, col("tank_energy"), lw=0.8)
        axes[3][j].set_ylabel("tank energy [J]")
        axes[3][j].set_xlabel("time [s]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    axes[1][0].legend(fontsize=7)
    fig.suptitle(
        f"one deployed episode per model, E_up {env_config['e_up']:g} J, "
        f"flow limit {env_config['edot_low']:g} W"
    )
    fig.tight_layout()
    fig.savefig(out / "traces.png", dpi=100)
    plt.close(fig)


def training_energy(recording: Path, out: Path) -> Path:
    """``out`` (a PNG): the tank energy over the ticks of the earliest and the latest training
    episode a run's recording (``training.rrd``) traced, beside its budget: how training
    changed the way the policy spends the tank. ValueError when the recording traced fewer
    than two episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deploy.recording import read_entities, read_scalars

    traced = sorted(
        int(name.split("/")[2][2:])
        for name in read_entities(recording)
        if name.startswith("/energy/ep") and name.endswith("/tank")
    )
    if len(traced) < 2:
        raise ValueError(f"{recording}: {len(traced)} traced training episode(s); need two")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n, label in ((traced[0], "early"), (traced[-1], "late")):
        ticks, energy = read_scalars(recording, f"energy/ep{n:05d}/tank")
        ax.plot(ticks * 1e-3, energy, label=f"{label}: training episode {n}")
    _, e_up = read_scalars(recording, "energy/e_up")
    if len(e_up):
        ax.axhline(e_up[0], color="r", ls="--", lw=1, label="E_up")
    ax.set_xlabel("time in the episode [s]")
    ax.set_ylabel("tank energy [J]")
    run = recording.parent
    # A sweep's seed directory (OUT/<config>/seed<k>) says which config it trained.
    name = f"{run.parent.name} {run.name}" if run.name.startswith("seed") else run.name
    ax.set_title(f"{name}: tank energy of an early and a late training episode")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

"""Evaluation actors: deterministic test episodes of a saved policy in a given config and mode.

`EvaluationActor` is a plain class (testable without Ray); `remote_evaluation_actor()` builds
its Ray actor class. One actor serves any number of (checkpoint, config, tank mode) requests:
it keeps the agents it loaded (by checkpoint path) and the envs it built (by env settings).

Action selection is Recovery RL's, deterministic: ``Agent.act(obs, deterministic=True)`` (the
task policy's mean action, replaced by the recovery policy's when ``Q_risk > eps_risk``). The
agent's actions are normalised, so the env is wrapped in `maze.wrappers.NormalizedActions`.

Weights come from `learner.load_checkpoint` (safetensors + JSON; never a pickle). The env
follows the setpoint semantics the policy was trained with (``setpoint`` and ``windup`` of the
checkpoint's run metadata; a checkpoint without them was trained with the measured setpoint).

Per-episode record (`EPISODE_RECORD_FIELDS`, built by `actors.episodes.evaluation_record`;
plain Python scalars plus one list):

* ``success``: reached the goal;
* ``violation_force`` / ``violation_tank`` / ``violation_flow``: the constraint was measured
  violated at any tick of the episode (the env checks all three every tick, enforced or not);
* ``violation``: an ENFORCED violation ended the episode (``info["cost"]``);
* ``steps``: env steps; ``duration_s``: the simulated time the episode ran, the control ticks
  actually run times the tick ``dt`` (``steps * ticks_per_step * dt``, except that an enforced
  violation stops its last step at the violating tick);
* ``energy_used``: ``E_up`` minus the final tank energy [J];
* ``progress_m``: the geodesic distance to the exit at reset minus at the end [m];
* ``filtered_share``: the share of the episode's control ticks whose command the passivity
  layer scaled (0 without the layer);
* ``commanded_power_w``: with ``evaluate(commanded=True)``, the mean over the episode's ticks
  of the power the commanded spring would have drawn from the tank before the layer scaled it
  [W, positive when drawing]; NaN otherwise;
* ``peak_force_n``: the largest contact force at any control tick of the episode (the norm of
  the F/T sensor's force, as the force limit reads it) [N];
* ``tank_energy``: the tank energy after reset and after every step (``steps + 1`` values) [J].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from actors.episodes import EPISODE_RECORD_FIELDS, EpisodeTally, evaluation_record

# The record's fields are defined with the record builder; they are part of this module's
# interface too, as the fields of what `EvaluationActor.evaluate` returns.
__all__ = ["EPISODE_RECORD_FIELDS", "EvaluationActor", "remote_evaluation_actor"]


def _config_key(config: Any) -> str:
    import json

    if isinstance(config, Mapping):
        return json.dumps(
            {k: (sorted(v) if k == "enforce" else v) for k, v in config.items()}, sort_keys=True
        )
    return str(config)


class EvaluationActor:
    """Runs deterministic test episodes of saved policies (see the module docstring)."""

    def __init__(self, ticks_per_step: int = 100) -> None:
        import torch

        torch.set_num_threads(1)  # one core per actor; several actors share a machine
        self.ticks_per_step = int(ticks_per_step)
        self._agents: dict[str, Any] = {}
        self._setpoints: dict[str, dict[str, Any]] = {}
        self._envs: dict[tuple, Any] = {}

    def _agent(self, checkpoint: str) -> Any:
        key = str(Path(checkpoint).resolve())
        if key not in self._agents:
            from learner import load_checkpoint

            agent, meta = load_checkpoint(key, device="cpu")
            self._setpoints[key] = setpoint_settings(meta)
            self._agents[key] = agent
        return self._agents[key]

    def _env(
        self,
        config: Any,
        tank_mode: str,
        max_steps: int,
        setpoint: Mapping[str, Any],
        trace: bool = False,
    ) -> Any:
        key = (
            _config_key(config),
            str(tank_mode),
            int(max_steps),
            setpoint["setpoint"],
            setpoint["windup"],
            setpoint.get("task", "maze"),
            bool(trace),
        )
        if key not in self._envs:
            from maze.tasks import task
            from maze.wrappers import NormalizedActions

            cfg = dict(config) if isinstance(config, Mapping) else config
            self._envs[key] = NormalizedActions(
                task(setpoint.get("task", "maze")).make_env(
                    config=cfg,
                    tank_mode=tank_mode,
                    max_steps=int(max_steps),
                    ticks_per_step=self.ticks_per_step,
                    setpoint=setpoint["setpoint"],
                    windup=setpoint["windup"],
                    trace=bool(trace),
                )
            )
        return self._envs[key]

    def evaluate(
        self,
        checkpoint: str,
        config: str | Mapping[str, Any],
        tank_mode: str,
        seeds: Sequence[int],
        max_steps: int = 200,
        commanded: bool = False,
    ) -> list[dict[str, Any]]:
        """One episode per seed in `seeds` (the env reset seed); returns their records.

        commanded: also measure ``commanded_power_w``, the mean power the policy's commands
        would have drawn from the tank without the layer's scaling (from the env's tick
        traces, which cost a little time); NaN otherwise."""
        agent = self._agent(checkpoint)
        setpoint = self._setpoints[str(Path(checkpoint).resolve())]
        env = self._env(config, tank_mode, max_steps, setpoint, trace=commanded)
        dims = (env.observation_space.shape[0], env.action_space.shape[0])
        if (agent.config.obs_dim, agent.config.act_dim) != dims:
            raise ValueError(
                f"checkpoint {checkpoint} is for obs_dim={agent.config.obs_dim}, "
                f"act_dim={agent.config.act_dim}; the {setpoint.get('task', 'maze')} task "
                f"needs {dims[0]} and {dims[1]}"
            )
        base = env.unwrapped
        e_up, dt = float(base.config.tank.e_up), float(base.dt)
        records = []
        for seed in seeds:
            obs, info = env.reset(seed=int(seed))
            trace = [float(info["tank_energy"])]
            tally = EpisodeTally(start_distance=float(info["distance"]))
            ticks = 0
            while True:
                action, act_info = agent.act(np.asarray(obs, np.float32), deterministic=True)
                obs, reward, terminated, truncated, info = env.step(action)
                tally.add(reward, info, recovery=bool(act_info["recovery"]))
                if commanded:
                    tally.add_commanded(info["trace"])
                ticks += int(info["ticks"])
                trace.append(float(info["tank_energy"]))
                if terminated or truncated:
                    break
            records.append(evaluation_record(seed, tally, info, e_up, ticks * dt, trace))
        return records

    def run_episodes(
        self,
        checkpoint: str,
        config: str | Mapping[str, Any],
        tank_mode: str,
        n_episodes: int,
        first_seed: int = 0,
        max_steps: int = 200,
    ) -> list[dict[str, Any]]:
        """`n_episodes` episodes with reset seeds ``first_seed, first_seed + 1, ...``."""
        seeds = range(int(first_seed), int(first_seed) + int(n_episodes))
        return self.evaluate(checkpoint, config, tank_mode, list(seeds), max_steps)

    def ping(self) -> bool:
        return True


def setpoint_settings(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The task and setpoint semantics a checkpoint's policy was trained with, from its
    metadata (``load_checkpoint``'s meta): ``{"setpoint": ..., "windup": ..., "task": ...}``,
    the maze with the measured setpoint for a checkpoint that does not say."""
    from maze.env import WINDUP_MAX

    run = (meta.get("extra") or {}).get("run") or {}
    return {
        "setpoint": str(run.get("setpoint", "measured")),
        "windup": float(run.get("windup", WINDUP_MAX)),
        "task": str(run.get("task", "maze")),
    }


def remote_evaluation_actor(num_cpus: float = 1, max_restarts: int = 2) -> Any:
    """The Ray actor class of EvaluationActor (a lost request may be retried)."""
    import ray

    return ray.remote(num_cpus=num_cpus, max_restarts=max_restarts, max_task_retries=2)(
        EvaluationActor
    )

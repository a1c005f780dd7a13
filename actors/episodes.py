"""Per-episode statistics of the rollout and evaluation actors, built in one place.

An actor keeps an `EpisodeTally` of the running episode, adds every env step to it and, when
the episode ends, turns it into a record:

* `episode_record`: the rollout actors' record (`EPISODE_FIELDS`, one entry per finished
  episode in a fragment's ``"episodes"`` and in `RolloutActor.evaluate`);
* `evaluation_record`: the evaluation actors' record (`EPISODE_RECORD_FIELDS`).

Both share the outcome fields (success, violations, steps, energy used), so the two kinds of
episode always count them alike.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from maze.config import VIOLATION_TYPES

#: Per-episode statistics in a rollout fragment's ``"episodes"`` dict (one array entry per
#: episode that ended inside the fragment).
EPISODE_FIELDS = (
    "success",  # reached the goal
    "terminated",  # ended by goal or enforced violation
    "truncated",  # ended by the time limit
    "violation",  # an enforced violation ended the episode (cost 1 on the last step)
    *(f"violation_{k}" for k in VIOLATION_TYPES),  # measured at least once (enforced or not)
    "energy_used",  # E_up - final tank energy [J]
    "tank_energy",  # final tank energy [J]
    "steps",  # duration in env steps
    "recovery_rate",  # share of the episode's steps the recovery policy acted
    "return",  # undiscounted sum of rewards
)

#: Fields of an evaluation actor's episode record (see `actors.evaluation`).
EPISODE_RECORD_FIELDS = (
    "seed",
    "success",
    "violation",
    *(f"violation_{k}" for k in VIOLATION_TYPES),
    "steps",
    "duration_s",
    "energy_used",
    "progress_m",  # geodesic distance to the exit at reset minus at the end [m]
    "filtered_share",  # share of the episode's control ticks the passivity layer scaled
    "commanded_power_w",  # mean power the commands would have drawn before the layer [W]
    "peak_force_n",  # the largest contact force of the episode [N]
    "tank_energy",
)


def _no_violations() -> dict[str, bool]:
    return dict.fromkeys(VIOLATION_TYPES, False)


@dataclass
class EpisodeTally:
    """Running statistics of one episode: env steps, return, recovery steps and which
    constraints were measured violated at least once (enforced or not)."""

    steps: int = 0
    ret: float = 0.0
    recovery: int = 0
    violated: dict[str, bool] = field(default_factory=_no_violations)
    start_distance: float = math.nan  # geodesic distance to the exit at reset [m]
    distance: float = math.nan  # ... after the latest step
    ticks: int = 0  # control ticks run
    filtered_ticks: int = 0  # ticks the passivity layer scaled the command
    commanded_work: float = 0.0  # sum over traced ticks of the commanded spring power [W]
    commanded_ticks: int = 0  # ticks in commanded_work
    peak_force: float = 0.0  # largest contact force of any tick so far [N]

    def add(self, reward: float, info: Mapping[str, Any], recovery: bool = False) -> None:
        """One env step: its reward, the env's step `info` and whether recovery acted."""
        self.steps += 1
        self.ret += float(reward)
        self.recovery += int(recovery)
        for k in VIOLATION_TYPES:
            self.violated[k] = self.violated[k] or bool(info["violations"][k])
        self.distance = float(info.get("distance", math.nan))
        self.ticks += int(info.get("ticks", 0))
        self.filtered_ticks += int(info.get("filter_interventions", 0))
        self.peak_force = max(self.peak_force, float(info.get("force_max", 0.0)))

    def add_commanded(self, trace: Mapping[str, Any]) -> None:
        """One step's tick traces (``PassiveMazeEnv(trace=True)``): the spring power each
        command asked for, the applied power divided by the layer's scaling alpha (a tick
        scaled to alpha = 0 asked for an unknown power and is left out)."""
        import numpy as np

        alpha = np.asarray(trace["alpha"], dtype=float)
        ok = alpha > 0
        self.commanded_work += float(np.sum(np.asarray(trace["spring_power"])[ok] / alpha[ok]))
        self.commanded_ticks += int(np.count_nonzero(ok))


def _outcome(tally: EpisodeTally, info: Mapping[str, Any], e_up: float) -> dict[str, Any]:
    """The fields both records share; `info` is the env info of the episode's last step."""
    return {
        "success": bool(info["success"]),
        "violation": bool(info["cost"] > 0),
        **{f"violation_{k}": tally.violated[k] for k in VIOLATION_TYPES},
        "steps": tally.steps,
        "energy_used": e_up - float(info["tank_energy"]),
    }


def episode_record(
    tally: EpisodeTally,
    info: Mapping[str, Any],
    e_up: float,
    terminated: bool,
    truncated: bool,
) -> dict[str, Any]:
    """The `EPISODE_FIELDS` record of a finished episode; `info` is the env info of its last
    step and `e_up` the tank's upper energy bound [J]."""
    rec = {
        **_outcome(tally, info, e_up),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "tank_energy": float(info["tank_energy"]),
        "recovery_rate": tally.recovery / tally.steps,
        "return": tally.ret,
    }
    return {k: rec[k] for k in EPISODE_FIELDS}


def evaluation_record(
    seed: int,
    tally: EpisodeTally,
    info: Mapping[str, Any],
    e_up: float,
    duration_s: float,
    tank_energy: Sequence[float],
) -> dict[str, Any]:
    """The `EPISODE_RECORD_FIELDS` record of a finished test episode: its reset `seed`, the
    simulated time it ran and its tank energy after reset and after every step (a list)."""
    rec = {
        **_outcome(tally, info, e_up),
        "seed": int(seed),
        "duration_s": duration_s,
        "progress_m": tally.start_distance - tally.distance,
        "filtered_share": tally.filtered_ticks / tally.ticks if tally.ticks else 0.0,
        "commanded_power_w": tally.commanded_work / tally.commanded_ticks
        if tally.commanded_ticks
        else math.nan,
        "peak_force_n": tally.peak_force,
        "tank_energy": list(tank_energy),
    }
    return {k: rec[k] for k in EPISODE_RECORD_FIELDS}

"""The control process's simulated robot (``deploy.controller``): a task's env (the maze's
:class:`maze.env.PassiveMazeEnv` by default, or the peg-in-hole's) and its impedance/tank
loop, one tick at a time, with the controller's action, hold and episode semantics; no clock
and no I/O.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the env is imported where it is built, to keep this module light
    from maze.env import StepStats
    from passivity import ImpedanceGains


class ControlCore:
    """The simulated robot and its impedance/tank loop, one tick at a time (no clock, no I/O)."""

    def __init__(
        self,
        config: str = "eb6-ef5",
        layer: bool = True,
        seed: int = 0,
        ticks_per_policy: int = 100,
        task: str = "maze",
    ) -> None:
        from maze.tasks import task as task_named
        from passivity import TankMode

        mode = TankMode.FILTER if layer else TankMode.MONITOR
        self.task = task_named(task)
        self.env = self.task.make_env(
            config=config, tank_mode=mode, ticks_per_step=ticks_per_policy
        )
        self._low = np.asarray(self.env.action_space.low, dtype=np.float64)
        self._high = np.asarray(self.env.action_space.high, dtype=np.float64)
        self.adaptive = self.env.config.adaptive is not None
        # A self-adaptive tank's decisions (reset and fresh actions: where it adapts) and the
        # range of its level [J] and flow limit [W] over them.
        self.decisions = 0
        self.level_range = [math.inf, -math.inf]
        self.flow_limit_range = [math.inf, -math.inf]
        self.seed = seed
        self.episode = 0
        self.reset()

    @property
    def commanded(self) -> ImpedanceGains | None:
        """The gains the next tick is asked to apply (``PassiveMazeEnv.commanded_gains``)."""
        return self.env.commanded_gains

    def reset(self) -> np.ndarray:
        """Reset the env for the current episode (seed ``seed + episode``); holds its gains."""
        obs, _ = self.env.reset(seed=self.seed + self.episode)
        self.episode_ticks = 0
        self._decided()
        return obs

    def apply(self, action: np.ndarray) -> None:
        """A fresh normalised action, with ``PassiveMazeEnv.step``'s setpoint semantics (a
        self-adaptive tank adapts its level and flow limit here)."""
        from maze.wrappers import to_physical

        self.env.command(to_physical(action, self._low, self._high))
        self._decided()

    def _decided(self) -> None:
        if self.adaptive:
            p = self.env.tank.params
            self.decisions += 1
            lo, hi = self.level_range
            self.level_range = [min(lo, p.e_up), max(hi, p.e_up)]
            lo, hi = self.flow_limit_range
            self.flow_limit_range = [min(lo, p.edot_low), max(hi, p.edot_low)]

    def tank_summary(self) -> dict[str, Any]:
        """The tank for the summary: the energy left of the budget and the config's bounds (an
        adaptive tank's outer ones); a self-adaptive tank adds the adapted level and flow limit
        in force, its working tank, reserve and contact measure, and their ranges so far."""
        env, tank = self.env, self.env.tank
        out: dict[str, Any] = {
            "energy": tank.total,
            "e_up": env.config.tank.e_up,
            "edot_low": env.config.tank.edot_low,
        }
        if self.adaptive:
            out.update(
                level=tank.params.e_up,
                flow_limit=tank.params.edot_low,
                working=tank.energy,
                reserve=tank.reserve,
                contact=tank.contact,
                decisions=self.decisions,
                level_range=list(self.level_range),
                flow_limit_range=list(self.flow_limit_range),
            )
        return out

    def hold(self) -> None:
        """No new displacement; the commanded stiffness becomes the applied one."""
        self.env.hold()

    def tick(self) -> StepStats:
        """One 1 ms control tick; its stats."""
        stats = self.env.run_ticks(1)
        self.episode_ticks += 1
        return stats

    def observation(self) -> np.ndarray:
        """The env's observation of the present state (float32, 9)."""
        return self.env.observation()

    def tip_xy(self) -> np.ndarray:
        return self.env.data.site_xpos[self.env.scene.tip_site][:2]

    def in_goal(self) -> bool:
        """The task's success: the tip through the maze's exit, or the peg inserted."""
        lay, tip = self.env.layout, self.env.data.site_xpos[self.env.scene.tip_site]
        if self.task.name == "maze":
            return bool(lay.in_goal(lay.to_maze(tip)))
        return bool(lay.inserted(tip))

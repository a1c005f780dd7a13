"""``PassiveMaze-v0``: blind maze exploration by touch with a variable impedance controller.

One env step is one policy decision ``a = (dp_x, dp_y, k1, k2)`` held for ``ticks_per_step``
1 ms control ticks (default 100: a 10 Hz policy). At 10 Hz the paper's largest 3 cm step asks
for at most 0.3 m/s, a moderate speed for contact exploration; the impedance settles a 3 cm step
in about 0.2 to 0.4 s at the allowed stiffnesses, so consecutive steps overlap smoothly.

Setpoint semantics (``setpoint``): with ``"measured"`` (the default) each decision sets the setpoint
to the *measured* tool-tip position plus ``(dp_x, dp_y, 0)`` (z held on the maze plane,
orientation held at the reset orientation), as a step (not interpolated). Relative to the
measurement, a policy pushing into a wall cannot wind the setpoint up: the static contact force
is at most ``k1 * |dp|`` (42 N at the bounds), so the 40 N force constraint is reachable only by
stiff, large pushes and impacts, which the wrench before the step does not show. With
``"integrated"`` the action moves the previous setpoint, the paper's ``x_d <- x_d + dp``, and the
result is kept within ``windup`` (default 6 cm) of the measured tip in the maze plane: pushing on
into a wall builds the contact force up step by step (up to ``k1 * windup``), so the wrench shows
a violation coming, while the bound keeps a blocked setpoint from running away.

Observation ``Box(9)`` float32: F/T wrench ``[fx, fy, fz, tx, ty, tz]`` (N, Nm; world frame,
external wrench on the tool with the tool's weight and inertia removed; torques about the sensor
point) then tool-tip position ``[px, py, pz]`` (m, world). ``obs[:6]`` (the wrench) is the
state of the safety critic and the recovery policy; ``obs`` whole is the task policy's state.

Action ``Box(4)`` float32 in physical units: ``dp_x, dp_y`` in [-0.03, 0.03] m, ``k1, k2`` in
[300, 1000] N/m. Finite actions outside the bounds are clipped to them; NaN or infinite actions
raise ``ValueError`` before anything reaches the physics.

Reward (docs/design/SAFE_RL.md): ``-400 * d`` with ``d`` the geodesic distance to the goal, around
the centre wall with a clearance (see :meth:`MazeLayout.path_distance`), ``-250`` on a force
violation, ``+1000`` on reaching the exit. With ``reward="progress"`` the distance term becomes
``400 * (d_prev - d)``, the potential-based form of the same shaping: the paper's per-step penalty,
together with termination on a violation, makes ending the episode on a wall the best a policy can
do early in training (an episode that ends pays no more distance penalties), which plain SAC finds
at once. ``energy_cost`` (default 0, off) subtracts that many reward units per joule the tank
gave over the step (its net drop), so each action pays for its own energy: a budget that ends
the episode is otherwise felt only at the step that empties the tank, which need not be the
step that spent the most. :func:`maze.reward.compute_reward` computes it (the offline data's
relabelling too), and ``info`` has its parts (``reward_progress`` or ``reward_distance``,
``reward_collision``, ``reward_goal``, ``reward_energy``, ``reward_flow``). ``flow_cost``
(default 0, off) is the same for the flow limit, where one is enforced: a step whose peak
drain reaches half the limit starts to pay, linearly up to ``flow_cost`` at the limit, so that
the policy sees the power it commands before a violation ends the episode. ``budget_margin``
(default 0, off) raises the enforced budget's lower bound by that share of the budget
(:meth:`ExperimentConfig.with_budget_margin`): training against a tighter budget than the
deployed one. Constraints are checked at every tick; an
enforced violation stops the step at that tick and terminates the episode; the time limit
truncates.

Control interface: ``step`` is :meth:`PassiveMazeEnv.command` (new setpoint and gains from a
physical action) followed by :meth:`PassiveMazeEnv.run_ticks` (``ticks_per_step`` ticks), then
the reward and the episode bookkeeping. A real-time controller drives the same two calls tick by
tick, with :meth:`PassiveMazeEnv.hold` on a stale action and
:meth:`PassiveMazeEnv.observation` at the policy rate; ``gains``, ``commanded_gains`` and
``setpoint`` read the controller's state.

Self-adaptive tank (configs ``ad<B>``, ``ad<B>-ef<F>``; docs/design/ADAPTIVE_TANK.md): at every
:meth:`PassiveMazeEnv.command` the tank's level and flow limit adapt to the largest contact force
measured since the previous command, inside the outer budget and flow bound of the config; the
ticks then run against the adapted values. ``info["tank_energy"]`` is always the energy left of
the budget (``config.tank.e_up``): tank plus reserve; ``info`` adds ``tank_level``,
``tank_flow_limit`` (in force during the step), ``tank_working`` and ``tank_reserve`` (the two
parts of ``tank_energy``), for every config (a fixed tank: its own bounds and no reserve).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from maze.config import ExperimentConfig
from maze.impedance_env import ImpedanceTaskEnv
from maze.reward import Reward
from maze.scene import Q_READY, MazeLayout, SceneModel, build_scene
from maze.spaces import (
    ACTION_HIGH,
    ACTION_LOW,
    DP_MAX,
    K_MAX,
    K_MIN,
    OBS_SCALE,
    RISK_SLICE,
    RISK_STATES,
    SETPOINTS,
    WINDUP_MAX,
    RiskState,
    Setpoint,
    action_space,
    check_options,
    observation_space,
    validate_action,
)
from maze.ticks import StepStats
from passivity import (
    AdaptiveEnergyTank,
    ImpedanceGains,
    TankMode,
    impedance_gains,
    motion_frame,
)

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "DP_MAX",
    "K_MAX",
    "K_MIN",
    "OBS_SCALE",
    "RISK_SLICE",
    "RISK_STATES",
    "SETPOINTS",
    "WINDUP_MAX",
    "PassiveMazeEnv",
    "RiskState",
    "Setpoint",
    "StepStats",
]


class PassiveMazeEnv(ImpedanceTaskEnv):
    """The maze exploration task. See the module docstring for spaces, reward and semantics;
    the controller, tank and tick loop are `maze.impedance_env.ImpedanceTaskEnv`'s."""

    def __init__(
        self,
        config: str | ExperimentConfig | dict[str, Any] = "agnostic",
        tank_mode: str | TankMode = TankMode.MONITOR,
        ticks_per_step: int = 100,
        max_steps: int = 200,
        reward: Reward = "distance",
        trace: bool = False,
        layout: MazeLayout | None = None,
        render_mode: str | None = None,
        native_loop: bool | None = None,
        setpoint: Setpoint = "measured",
        windup: float = WINDUP_MAX,
        energy_cost: float = 0.0,
        budget_margin: float = 0.0,
        flow_cost: float = 0.0,
    ) -> None:
        config_ = ExperimentConfig.parse(config).with_budget_margin(budget_margin)
        mode = TankMode.parse(tank_mode)
        self.reward_kind = check_options(
            ticks_per_step, max_steps, render_mode, reward, setpoint, windup, energy_cost,
            flow_cost,
        )  # fmt: skip
        self.energy_cost = float(energy_cost)
        self.flow_cost = float(flow_cost)
        self.setpoint_kind = setpoint
        self.windup = float(windup)
        scene: SceneModel = build_scene(layout)
        self._init_core(
            scene, config_, mode, ticks_per_step, max_steps, trace, render_mode, native_loop
        )
        self.scene: SceneModel = scene
        self.layout = scene.layout
        self.action_space = action_space()
        self.observation_space = observation_space(self.layout)
        self._q_ready = self._solve_ik(self._start_center(), Q_READY)

    # ------------------------------------------------------------------ reset
    def _ik_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """The maze keeps the bounds its published runs were made with: each joint within the
        range of the joint after it (``jnt_range[1:8]``; the last gets the first sphere's
        empty range, which pins joint 7, the tool's roll about its own axis, on which the
        tip's position and the tool's tilt do not depend, at -0.05 rad). The reset posture,
        and with it every recorded trajectory, stays what it was; other tasks use the arm's
        own ranges (`ImpedanceTaskEnv._ik_ranges`)."""
        ranges = self.model.jnt_range[1:8]
        return ranges[:, 0] + 0.05, ranges[:, 1] - 0.05

    def _start_center(self) -> np.ndarray:
        x0, x1, y0, y1 = self.layout.start_box
        return np.array([*self.layout.to_world([(x0 + x1) / 2, (y0 + y1) / 2]), self.layout.tip_z])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        m, d, s, lay = self.model, self.data, self.scene, self.layout
        mujoco.mj_resetData(m, d)
        rng = self.np_random
        x0, x1, y0, y1 = lay.start_box
        start = np.array([*lay.to_world([rng.uniform(x0, x1), rng.uniform(y0, y1)]), lay.tip_z])
        if options and "start" in options:
            start = np.asarray(options["start"], dtype=float)
        d.qpos[s.arm_qpos] = self._solve_ik(start, self._q_ready, iters=60)
        for (xa, xb, ya, yb), adr in zip(lay.sphere_regions(), s.sphere_qpos, strict=True):
            xy = lay.to_world([rng.uniform(xa, xb), rng.uniform(ya, yb)])
            d.qpos[adr : adr + 7] = (*xy, lay.table_z + lay.sphere_radius, 1, 0, 0, 0)
        mujoco.mj_forward(m, d)
        self._x_des = d.site_xpos[s.tip_site].copy()
        self._x_des[2] = lay.tip_z
        self._rot_des = d.site_xmat[s.tip_site].reshape(3, 3).copy()
        self._frame = motion_frame(np.array([1.0, 0.0]))
        self._gains = impedance_gains(K_MIN, K_MIN, self._frame)
        self._commanded = self._gains  # until the first command: hold the reset gains
        self._reset_tank()
        self._steps = 0
        self._energy_used = 0.0
        self._last_distance = self._distance()
        obs = self.observation()
        info = {
            "tool_pos": obs[6:].copy(),
            "wrench": obs[:6].copy(),
            "tank_energy": self.tank.total,
            "distance": self._distance(),
            **self._tank_info(),
        }
        return obs, info

    def _distance(self) -> float:
        tip = self.data.site_xpos[self.scene.tip_site]
        return self.layout.path_distance(self.layout.to_maze(tip))

    # ------------------------------------------------------------------ step
    def _outcome(self, obs: np.ndarray) -> tuple[float, bool, dict[str, Any]]:
        """The maze's distance (around the centre wall) and success (through the exit)."""
        xy = self.layout.to_maze(obs[6:])
        return self.layout.path_distance(xy), self.layout.in_goal(xy), {}

    def command(self, action: Any) -> ImpedanceGains:
        """Apply a physical action ``(dp_x [m], dp_y [m], k1 [N/m], k2 [N/m])`` without
        advancing the physics, exactly as ``step`` does before its ticks.

        The setpoint moves by ``(dp_x, dp_y, 0)`` from the *measured* tool tip (``setpoint=
        "measured"``) or from the previous setpoint, kept within ``windup`` of the measured tip
        (``"integrated"``), with z on the maze plane; the motion frame turns to the
        displacement (kept when it is near zero), and the commanded stiffness becomes ``k1``
        along it and ``k2`` across it. With a self-adaptive tank the tank adapts its level and
        flow limit to the largest contact force measured since the last command (the decision's
        adaptation, docs/design/ADAPTIVE_TANK.md). Finite values outside the action space are
        clipped to it; a wrong size or a NaN / infinite entry raises ValueError naming the
        action, and nothing changes. Returns the commanded gains.
        """
        self._require_reset("command")
        a = validate_action(action)
        x_meas = self.data.site_xpos[self.scene.tip_site]
        if self.setpoint_kind == "measured":
            x, y = x_meas[0] + a[0], x_meas[1] + a[1]
        else:
            # Bounded wind-up: the lead over the measured tip is clipped in the plane, so a
            # setpoint blocked by a wall presses with at most k * windup.
            lead = self._x_des[:2] + a[:2] - x_meas[:2]
            norm = float(np.hypot(lead[0], lead[1]))
            if norm > self.windup:
                lead *= self.windup / norm
            x, y = x_meas[0] + lead[0], x_meas[1] + lead[1]
        self._x_des = np.array([x, y, self.layout.tip_z])
        self._frame = motion_frame(a[:2], self._frame)
        self._commanded = impedance_gains(float(a[2]), float(a[3]), self._frame)
        if isinstance(self.tank, AdaptiveEnergyTank):
            self.tank.adapt(max(self._contact_force(), self._force_peak))
            self._force_peak = 0.0
        return self._commanded

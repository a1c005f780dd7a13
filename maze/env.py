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
``reward_collision``, ``reward_goal``, ``reward_energy``). ``budget_margin`` (default 0, off)
raises the enforced budget's lower bound by that share of the budget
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

import ctypes
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args

import gymnasium as gym
import mujoco
import numpy as np

from maze import native
from maze.config import CONSTRAINTS, ExperimentConfig
from maze.reward import Reward, check_reward, compute_reward
from maze.scene import Q_READY, MazeLayout, SceneModel, build_scene
from passivity import (
    AdaptiveEnergyTank,
    EnergyTank,
    ImpedanceController,
    ImpedanceGains,
    TankMode,
    impedance_gains,
    motion_frame,
)

_BODY = mujoco.mjtObj.mjOBJ_BODY
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_minimum, _maximum = np.minimum, np.maximum

#: Setpoint semantics (module docstring): relative to the measured tip, or integrated (the
#: paper's ``x_d <- x_d + dp``) with the wind-up bounded by ``windup``.
Setpoint = Literal["measured", "integrated"]
SETPOINTS: tuple[Setpoint, ...] = get_args(Setpoint)
#: Default bound of the integrated setpoint's distance from the measured tip [m]: two of the
#: largest steps, so one push shows its contact force before the next can violate (k1 = 1000
#: N/m at 6 cm is 60 N).
WINDUP_MAX = 0.06

DP_MAX = 0.03
K_MIN, K_MAX = 300.0, 1000.0
ACTION_LOW = np.array([-DP_MAX, -DP_MAX, K_MIN, K_MIN], dtype=np.float32)
ACTION_HIGH = np.array([DP_MAX, DP_MAX, K_MAX, K_MAX], dtype=np.float32)
#: Slice of the observation the safety critic and the recovery policy see (the wrench).
RISK_SLICE = slice(0, 6)
#: What the safety critic and the recovery policy may see: the paper's wrench, or the wrench and
#: the tool position (the training default: in free space the wrench is zero, so a wrench-only
#: critic cannot tell a tool next to a wall from one in the middle of a lane, and on this maze
#: most force violations are impacts from free space; docs/results/recovery_rl).
RiskState = Literal["wrench", "wrench+position"]
RISK_STATES: tuple[RiskState, ...] = get_args(RiskState)
#: Observation scale the learners normalise with (typical magnitudes, not bounds).
OBS_SCALE = np.array([40, 40, 40, 4, 4, 4, 0.15, 0.15, 0.15], dtype=np.float32)


@dataclass
class StepStats:
    """Accumulators of one run of the tick loop (:meth:`PassiveMazeEnv.run_ticks`)."""

    force_max: float = 0.0
    """Largest external force magnitude on the tool over the ticks [N]."""
    flow_min: float = np.inf
    """Most negative tank flow (power drawn from the tank) over the ticks [W]."""
    alpha_min: float = 1.0
    """Smallest spring scaling the passivity layer applied, in [0, 1]."""
    spring_work: float = 0.0
    """Energy the spring drew from the tank over the ticks [J]."""
    interventions: int = 0
    """Ticks on which the passivity layer changed the commanded action."""
    ticks: int = 0
    """Ticks run: fewer than asked when an enforced violation stopped the loop."""
    force: bool = False
    """A force-limit violation happened (enforced or not)."""
    tank: bool = False
    """A tank-budget violation happened (enforced or not)."""
    flow: bool = False
    """A tank-flow violation happened (enforced or not)."""
    trace: dict[str, np.ndarray] | None = None
    """Per-tick arrays (``qvel``, ``tau``, ``tank_energy`` (the working tank, after the tick),
    ``spring_power``, ``alpha``, ``tank_level`` and ``tank_flow_limit`` (the bounds in force)),
    one row per tick run, when the env was built with ``trace=True``; else None."""


class PassiveMazeEnv(gym.Env):
    """The maze exploration task. See the module docstring for spaces, reward and semantics."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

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
    ) -> None:
        self.config = ExperimentConfig.parse(config).with_budget_margin(budget_margin)
        self.tank_mode = TankMode.parse(tank_mode)
        if not isinstance(ticks_per_step, (int, np.integer)) or not 1 <= ticks_per_step <= 10_000:
            raise ValueError(f"ticks_per_step={ticks_per_step!r} must be an int in [1, 10000]")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps={max_steps!r} must be an int >= 1")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} must be None or 'rgb_array'")
        self.ticks_per_step = int(ticks_per_step)
        self.max_steps = int(max_steps)
        self.reward_kind = check_reward(reward)
        if setpoint not in SETPOINTS:
            raise ValueError(f"setpoint={setpoint!r} is not one of {SETPOINTS}")
        if (
            isinstance(windup, bool)
            or not isinstance(windup, (int, float))
            or not (np.isfinite(windup) and windup > 0)
        ):
            raise ValueError(f"windup={windup!r} must be a finite distance > 0 [m]")
        if (
            isinstance(energy_cost, bool)
            or not isinstance(energy_cost, (int, float))
            or not (np.isfinite(energy_cost) and energy_cost >= 0)
        ):
            raise ValueError(f"energy_cost={energy_cost!r} must be a finite reward per joule >= 0")
        self.energy_cost = float(energy_cost)
        self.setpoint_kind = setpoint
        self.windup = float(windup)
        self.trace = bool(trace)
        self.render_mode = render_mode
        self.scene: SceneModel = build_scene(layout)
        self.layout = self.scene.layout
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        if self.config.adaptive is None:
            self.tank = EnergyTank(self.config.tank, self.tank_mode)
        else:
            self.tank = AdaptiveEnergyTank(self.config.tank, self.config.adaptive, self.tank_mode)
        # Largest contact force [N] measured since the last command (adaptive tank only).
        self._force_peak = 0.0
        self.controller = ImpedanceController()

        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        lo = np.full(9, -np.inf, dtype=np.float32)
        hi = np.full(9, np.inf, dtype=np.float32)
        cx, cy = self.layout.center
        lo[6:] = (cx - 0.4, cy - 0.4, self.layout.table_z - 0.1)
        hi[6:] = (cx + 0.4, cy + 0.4, self.layout.table_z + 0.4)
        self.observation_space = gym.spaces.Box(lo, hi, dtype=np.float32)

        nv = self.model.nv
        self._jac = np.zeros((6, nv))
        self._wrench = np.zeros(6)
        self._acc = np.zeros(6)
        self._renderer: mujoco.Renderer | None = None
        self._q_ready = self._solve_ik(self._start_center(), Q_READY)
        self._kernel = native.load_kernel() if native_loop is not False else None
        if native_loop is True and self._kernel is None:
            raise RuntimeError("native_loop=True but the native tick loop could not be built")
        self._kstruct = native.Kernel()
        s = self.scene
        self._kstruct.torque_limit[:] = s.torque_limit
        self._kstruct.force_limit2 = self.config.force_limit**2
        self._kstruct.enforce_f = "force" in self.config.enforce
        self._kstruct.enforce_t = "tank" in self.config.enforce
        self._kstruct.enforce_q = "flow" in self.config.enforce
        self._kstruct.tip, self._kstruct.tool_body = s.tip_site, s.tool_body
        self._kstruct.ft_site, self._kstruct.force_adr = s.ft_site, s.force_adr
        self._kstruct.tool_mass, self._kstruct.dt = s.tool_mass, self.dt
        self._steps = 0
        # Gains in force (what the passivity layer applies) and gains commanded (what the tick
        # loop asks for); they differ while the layer in filter mode holds a stiffness change.
        self._gains: ImpedanceGains | None = None
        self._commanded: ImpedanceGains | None = None
        self._rot_des = np.eye(3)
        self._x_des = np.zeros(3)

    # ------------------------------------------------------------------ reset
    def _start_center(self) -> np.ndarray:
        x0, x1, y0, y1 = self.layout.start_box
        return np.array([*self.layout.to_world([(x0 + x1) / 2, (y0 + y1) / 2]), self.layout.tip_z])

    def _solve_ik(self, target: np.ndarray, q_init: np.ndarray, iters: int = 200) -> np.ndarray:
        """Tip at ``target`` with the tool pointing straight down (damped least squares)."""
        m, d, s = self.model, mujoco.MjData(self.model), self.scene
        q = q_init.copy()
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        z_down = np.array([0.0, 0.0, -1.0])
        for _ in range(iters):
            d.qpos[s.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            rot = d.site_xmat[s.tip_site].reshape(3, 3)
            err = np.concatenate((target - d.site_xpos[s.tip_site], np.cross(rot[:, 2], z_down)))
            if np.linalg.norm(err) < 1e-7:
                break
            mujoco.mj_jacSite(m, d, jp, jr, s.tip_site)
            jac = np.vstack((jp[:, s.arm_dof], jr[:, s.arm_dof]))
            # Only tilt matters for the orientation task: drop the yaw row's influence.
            jac[5] = 0.0
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
            # Stay near the nominal posture in the null space.
            null = np.eye(7) - np.linalg.pinv(jac) @ jac
            dq += 0.1 * null @ (Q_READY - q)
            q = np.clip(q + dq, m.jnt_range[1:8, 0] + 0.05, m.jnt_range[1:8, 1] - 0.05)
        return q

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
        self._force_peak = 0.0
        if isinstance(self.tank, AdaptiveEnergyTank):
            self.tank.reset(self._contact_force())
        else:
            self.tank.reset()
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

    def _tank_info(self) -> dict[str, float]:
        """The tank's bounds in force and its parts, for ``info``."""
        t = self.tank
        return {
            "tank_level": t.params.e_up,
            "tank_flow_limit": t.params.edot_low,
            "tank_working": t.energy,
            "tank_reserve": t.reserve,
        }

    # ------------------------------------------------------------------ sensing
    def external_wrench(self, out: np.ndarray | None = None) -> np.ndarray:
        """Bias-compensated F/T reading: external wrench on the tool, world frame, torque about
        the sensor point.

        The raw sensor measures what the sensor body exerts on the tool (in the sensor frame),
        which includes the tool's weight and inertial force: ``f_s + f_ext + m g = m a_c``. Both
        are removed with the tool's known mass and centre of mass (the tool's rotational inertia
        and gyroscopic moments are neglected: a 0.15 kg stick moving slowly).
        """
        m, d, s = self.model, self.data, self.scene
        w = self._wrench if out is None else out
        rot = d.site_xmat[s.ft_site].reshape(3, 3)
        acc = self._acc
        mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_BODY, s.tool_body, acc, 0)
        # cacc holds the proper acceleration a_c - g (MuJoCo accelerates the base by -g).
        inertial = s.tool_mass * acc[3:]
        w[:3] = inertial - rot @ d.sensordata[s.force_adr : s.force_adr + 3]
        lx, ly, lz = d.xipos[s.tool_body] - d.site_xpos[s.ft_site]
        ix, iy, iz = inertial
        w[3:] = (ly * iz - lz * iy, lz * ix - lx * iz, lx * iy - ly * ix)
        w[3:] -= rot @ d.sensordata[s.torque_adr : s.torque_adr + 3]
        return w

    def _contact_force(self) -> float:
        """Magnitude of the measured external force on the tool [N]."""
        f = self.external_wrench()[:3]
        return float(np.sqrt(f @ f))

    def observation(self) -> np.ndarray:
        """The observation of the present state, as ``step`` and ``reset`` return it, without
        advancing anything: float32 ``(9,)``, the external wrench ``[fx, fy, fz]`` [N],
        ``[tx, ty, tz]`` [Nm] (world frame, about the sensor point) then the tool-tip position
        ``[px, py, pz]`` [m] (world frame). A new array on every call."""
        obs = np.empty(9, dtype=np.float32)
        obs[:6] = self.external_wrench()
        obs[6:] = self.data.site_xpos[self.scene.tip_site]
        return obs

    def _distance(self) -> float:
        tip = self.data.site_xpos[self.scene.tip_site]
        return self.layout.path_distance(self.layout.to_maze(tip))

    # ------------------------------------------------------------------ step
    def _validate_action(self, action: Any) -> np.ndarray:
        """The action as float64 ``(4,)`` clipped to the action space; ValueError if it has the
        wrong size or a NaN / infinite entry."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ValueError(
                f"action={np.asarray(action).tolist()!r} has shape "
                f"{np.shape(action)}; expected (4,) = "
                "(dp_x [m], dp_y [m], k1 [N/m], k2 [N/m])"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(
                f"action={a.tolist()} contains NaN or inf; allowed: dp_x, dp_y in "
                f"[{-DP_MAX}, {DP_MAX}] m, k1, k2 in [{K_MIN}, {K_MAX}] N/m"
            )
        return np.clip(a, ACTION_LOW, ACTION_HIGH)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._require_reset("step")
        self.command(action)
        e_start = self.tank.total
        stats = self.run_ticks(self.ticks_per_step)
        self._steps += 1

        obs = self.observation()
        xy = self.layout.to_maze(obs[6:])
        dist = self.layout.path_distance(xy)
        success = self.layout.in_goal(xy)
        enforced = self.config.enforce
        fired = {k for k in CONSTRAINTS if getattr(stats, k) and k in enforced}
        drawn = max(e_start - self.tank.total, 0.0)
        parts = compute_reward(
            self.reward_kind, dist, self._last_distance, stats.force, success, drawn,
            self.energy_cost,
        )  # fmt: skip
        total = parts.pop("reward")
        self._last_distance = dist
        terminated = bool(success or fired)
        truncated = bool(not terminated and self._steps >= self.max_steps)
        self._energy_used += drawn
        info: dict[str, Any] = {
            "wrench": obs[:6].copy(),
            "tool_pos": obs[6:].copy(),
            "tank_energy": self.tank.total,
            "tank_flow_min": stats.flow_min,
            "alpha_min": stats.alpha_min,
            "stiffness": np.array(self._gains.k_action[:2]),
            "force_max": stats.force_max,
            "spring_work": stats.spring_work,
            "energy_drawn": drawn,
            **parts,  # reward_progress or reward_distance, _collision, _goal, _energy
            "filter_interventions": stats.interventions,
            "violations": {"force": stats.force, "tank": stats.tank, "flow": stats.flow},
            "cost": 1.0 if fired else 0.0,
            "success": success,
            "distance": dist,
            "ticks": stats.ticks,
            **self._tank_info(),
        }
        if stats.trace is not None:
            info["trace"] = stats.trace
        return obs, float(total), terminated, truncated, info

    # ------------------------------------------------------------------ control interface
    @property
    def native(self) -> bool:
        """True when the tick loop runs in the compiled kernel (``maze/kernel.c``), False when
        it runs in Python; both follow the same law (their trajectories agree to about 1e-6)."""
        return self._kernel is not None

    @property
    def setpoint(self) -> np.ndarray:
        """Position setpoint of the impedance spring: world frame [m], float64 ``(3,)``,
        read-only. Set by ``reset`` (the tip, z on the maze plane), :meth:`command` and
        :meth:`set_setpoint`; the orientation setpoint stays the one of the reset."""
        view = self._x_des.view()
        view.flags.writeable = False
        return view

    @property
    def gains(self) -> ImpedanceGains | None:
        """The impedance gains in force (stiffness [N/m, Nm/rad], damping [Ns/m, Nms/rad],
        ``k_action = (k1, k2, kz)`` in the motion frame). In filter mode the passivity layer
        may keep the previous gains for a while after a command; in monitor mode they are the
        commanded ones after the first tick. None before the first ``reset``."""
        return self._gains

    @property
    def commanded_gains(self) -> ImpedanceGains | None:
        """The gains the tick loop is asked to apply: those of the last :meth:`command`, or the
        gains in force at the last :meth:`hold` or ``reset``. None before the first ``reset``."""
        return self._commanded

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
        a = self._validate_action(action)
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

    def hold(self) -> ImpedanceGains:
        """Hold on what is in force: the setpoint is not moved and the commanded gains become
        the gains in force, so the stiffness cannot rise (in filter mode a stiffness change the
        layer was still holding back is dropped). The tank rules keep running on the next
        ticks. Returns the commanded gains (the very object :attr:`gains` holds)."""
        self._require_reset("hold")
        self._commanded = self._gains
        return self._commanded

    def set_setpoint(self, position: Any) -> None:
        """Place the position setpoint at ``position`` (world frame [m], shape ``(3,)``),
        keeping the orientation setpoint, the motion frame and the gains; e.g. the measured tip
        ``env.data.site_xpos[env.scene.tip_site]`` to hold the tool exactly where it is.
        ``step`` and :meth:`command` place the setpoint themselves. A wrong shape or a NaN /
        infinite entry raises ValueError naming the value."""
        self._require_reset("set_setpoint")
        x = np.array(position, dtype=np.float64)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"setpoint={x.tolist()!r} must be 3 finite coordinates [m]")
        self._x_des = x

    def run_ticks(self, n: int) -> StepStats:
        """Advance the physics by ``n`` 1 ms control ticks with the commanded gains and the
        setpoint (impedance law, tank / passivity layer, constraint checks, ``mj_step``), in
        the native kernel when built, else in Python.

        Stops early at the tick of an enforced violation (``StepStats.ticks`` says how many
        ran). Updates the gains in force and the tank; no reward, no step count, no time limit:
        that is ``step``'s bookkeeping. ``n`` must be an int >= 1.
        """
        self._require_reset("run_ticks")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n={n!r} ticks must be an int >= 1")
        if self._kernel is not None:
            stats = self._run_ticks_native(self._commanded, int(n))
        else:
            stats = self._run_ticks_python(self._commanded, int(n))
        tank = self.tank
        if stats.trace is not None:
            stats.trace["tank_level"] = np.full(stats.ticks, tank.params.e_up)
            stats.trace["tank_flow_limit"] = np.full(stats.ticks, tank.params.edot_low)
        # Energy the spring returned above the level: discarded, or banked by an adaptive tank.
        tank.settle()
        if stats.force_max > self._force_peak:
            self._force_peak = stats.force_max
        return stats

    def _require_reset(self, what: str) -> None:
        if self._gains is None:
            raise RuntimeError(f"call reset() before {what}()")

    def _run_ticks_native(self, commanded: ImpedanceGains, n_ticks: int) -> StepStats:
        """The loop of :meth:`_run_ticks_python`, in ``maze/kernel.c``."""
        m, d, s, k = self.model, self.data, self.scene, self._kstruct
        filt = self.tank_mode is TankMode.FILTER
        held = self._gains
        p = self.tank.params  # the bounds in force (adapted by an adaptive tank)
        k.energy, k.e_up, k.e_low, k.edot_low = self.tank.energy, p.e_up, p.e_low, p.edot_low
        k.filter = filt
        k6c, d6c = _block(commanded)
        k6h, d6h = _block(held)
        k.k6c[:], k.d6c[:] = k6c.ravel(), d6c.ravel()
        k.k6h[:], k.d6h[:] = k6h.ravel(), d6h.ravel()
        k.same = held is commanded or not filt
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], s.tip_site)
        k.nd[:] = self.controller.null_damping(self._jac[:, :7]).ravel()
        k.x_des[:] = self._x_des
        k.rd[:] = self._rot_des.ravel()
        trace = _new_trace(n_ticks) if self.trace else None
        if trace is not None:
            ptr = {key: v.ctypes.data_as(_DOUBLE_P) for key, v in trace.items()}
            k.tr_qvel, k.tr_tau = ptr["qvel"], ptr["tau"]
            k.tr_energy, k.tr_power, k.tr_alpha = (
                ptr["tank_energy"],
                ptr["spring_power"],
                ptr["alpha"],
            )
        else:
            k.tr_qvel = k.tr_tau = k.tr_energy = k.tr_power = k.tr_alpha = None
        if self._kernel.run_ticks(m._address, d._address, ctypes.byref(k), n_ticks) != 0:
            raise MemoryError("native tick loop could not allocate its Jacobian")
        self.tank.energy = k.energy
        self.tank.overflow += k.overflow
        if k.ticks:
            last = self.tank.last
            last.alpha, last.alpha_flow, last.flow = k.last_alpha, k.last_alpha_flow, k.last_flow
            last.hold, last.intervened = bool(k.last_hold), bool(k.last_intervened)
            last.budget_violation, last.flow_violation = bool(k.last_budget), bool(k.last_flowv)
        if filt:
            self._gains = commanded if (held is commanded or k.switched) else held
        else:
            self._gains = commanded
        stats = StepStats(
            force_max=k.force_max2**0.5,
            flow_min=k.flow_min,
            alpha_min=k.alpha_min,
            spring_work=k.work,
            interventions=k.interventions,
            ticks=k.ticks,
            force=bool(k.viol_f),
            tank=bool(k.viol_t),
            flow=bool(k.viol_q),
        )
        if trace is not None and k.ticks < n_ticks:
            trace = {key: v[: k.ticks] for key, v in trace.items()}
        stats.trace = trace
        return stats

    def _run_ticks_python(self, commanded: ImpedanceGains, n_ticks: int) -> StepStats:
        """The 1 kHz loop: impedance law, tank / passivity layer, constraint checks, mj_step.

        Per tick: Jacobian, twist, spring wrench for the commanded (and, while the layer holds
        it, the previous) stiffness, one tank tick, torque, one ``mj_step``, and the F/T check.
        Everything per decision (6x6 gains, the null-space damping matrix) is built once before
        the loop; the loop body is small NumPy products on preallocated arrays.
        """
        m, d, s = self.model, self.data, self.scene
        tank, tick_dt, cfg = self.tank, self.dt, self.config
        jac = self._jac
        jp, jr = jac[:3], jac[3:]
        ja = jac[:, :7]  # the arm's dofs come first in the model
        tip = s.tip_site
        x = d.site_xpos[tip]
        rot = d.site_xmat[tip]
        rd = self._rot_des
        x_des = self._x_des
        qvel = d.qvel[:7]
        ctrl = d.ctrl[:7]
        lo, hi = -s.torque_limit, s.torque_limit
        force_limit2 = cfg.force_limit**2
        enforce_f = "force" in cfg.enforce
        enforce_t = "tank" in cfg.enforce
        enforce_q = "flow" in cfg.enforce
        filt = self.tank_mode is TankMode.FILTER
        held = self._gains
        trace = _new_trace(n_ticks) if self.trace else None
        k6c, d6c = _block(commanded)
        k6h, d6h = _block(held)
        same = held is commanded or not filt
        mujoco.mj_jacSite(m, d, jp, jr, tip)
        null_damp = self.controller.null_damping(ja)
        acc, tool, mass = self._acc, s.tool_body, s.tool_mass
        ft_rot = d.site_xmat[s.ft_site]
        ft_force = d.sensordata[s.force_adr : s.force_adr + 3]
        err = np.empty(6)
        force_max2, flow_min, alpha_min, work, interventions = 0.0, np.inf, 1.0, 0.0, 0
        viol_force = viol_tank = viol_flow = False
        ticks = 0
        for i in range(n_ticks):
            mujoco.mj_jacSite(m, d, jp, jr, tip)
            eta = ja @ qvel
            rr = rd @ rot.reshape(3, 3).T
            err[:3] = x_des - x
            err[3:] = (
                0.5 * (rr[2, 1] - rr[1, 2]),
                0.5 * (rr[0, 2] - rr[2, 0]),
                0.5 * (rr[1, 0] - rr[0, 1]),
            )
            w_cmd = k6c @ err
            p_cmd = float(w_cmd @ eta)
            if same:
                w_hold, p_hold = w_cmd, p_cmd
            else:
                w_hold = k6h @ err
                p_hold = float(w_hold @ eta)
            t = tank.tick(p_cmd, p_hold, tick_dt)
            if t.hold:
                w, dmat, p_app = w_hold, d6h, p_hold
            else:
                w, dmat, p_app = w_cmd, d6c, p_cmd
                if not same:
                    # The commanded stiffness is now applied: it becomes the one to hold.
                    held, k6h, d6h, same = commanded, k6c, d6c, True
            alpha = t.alpha
            tau = ja.T @ (alpha * w - t.alpha_flow * (dmat @ eta)) - null_damp @ qvel
            _minimum(_maximum(tau, lo, out=tau), hi, out=ctrl)
            if trace is not None:
                trace["qvel"][i] = qvel
                trace["tau"][i] = ctrl
                trace["spring_power"][i] = alpha * p_app
                trace["alpha"][i] = alpha
            mujoco.mj_step(m, d)
            if trace is not None:
                trace["tank_energy"][i] = tank.energy
            # Constraints of this tick (the sensor stage of mj_step saw the tick's state): the
            # force part of external_wrench(), inlined.
            mujoco.mj_objectAcceleration(m, d, _BODY, tool, acc, 0)
            f = mass * acc[3:] - ft_rot.reshape(3, 3) @ ft_force
            f2 = float(f @ f)
            ticks = i + 1
            if f2 > force_max2:
                force_max2 = f2
            if t.flow < flow_min:
                flow_min = t.flow
            if alpha < alpha_min:
                alpha_min = alpha
            work -= t.flow * tick_dt
            interventions += t.intervened
            vf = f2 > force_limit2
            viol_force |= vf
            viol_tank |= t.budget_violation
            viol_flow |= t.flow_violation
            if (
                (vf and enforce_f)
                or (t.budget_violation and enforce_t)
                or (t.flow_violation and enforce_q)
            ):
                break
        self._gains = held if filt else commanded
        stats = StepStats(
            force_max=force_max2**0.5,
            flow_min=flow_min,
            alpha_min=alpha_min,
            spring_work=work,
            interventions=interventions,
            ticks=ticks,
            force=viol_force,
            tank=viol_tank,
            flow=viol_flow,
        )
        if trace is not None and ticks < n_ticks:
            trace = {k: v[:ticks] for k, v in trace.items()}
        stats.trace = trace
        return stats

    # ------------------------------------------------------------------ render
    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, 480, 640)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _new_trace(n_ticks: int) -> dict[str, np.ndarray]:
    """Per-tick trace arrays of one step (see ``trace=True``)."""
    return {
        "qvel": np.zeros((n_ticks, 7)),
        "tau": np.zeros((n_ticks, 7)),
        "tank_energy": np.zeros(n_ticks),
        "spring_power": np.zeros(n_ticks),
        "alpha": np.zeros(n_ticks),
    }


def _block(g) -> tuple[np.ndarray, np.ndarray]:
    """6x6 block-diagonal stiffness and damping of a set of gains."""
    k6 = np.zeros((6, 6))
    d6 = np.zeros((6, 6))
    k6[:3, :3] = g.k_trans
    k6[3:, 3:] = g.k_rot
    d6[:3, :3] = g.d_trans
    d6[3:, 3:] = g.d_rot
    return k6, d6

"""``PassivePegInHole-v0``: inserting a peg into a chamfered hole with the same arm, F/T sensor,
variable impedance controller, energy tank and passivity layer as the maze.

The peg is the arm's stick tool (radius 8 mm, rounded tip); the hole is square, 1.5 mm wider
than the peg on every side (half-width 9.5 mm), 30 mm deep, with a 2 mm 45-degree chamfer at
its rim, in a fixed 100 x 100 x 30 mm block on the table in front of the robot
(:class:`PegLayout`). An episode starts with the peg 10 mm above the block, its axis at a
random offset of up to 15 mm from the hole's (uniform over the disk), pointing straight down;
it succeeds when the peg's end is 15 mm deep in the hole.

One env step is one policy decision held for ``ticks_per_step`` 1 ms control ticks (default
100: a 10 Hz policy), as in the maze.

Observation ``Box(9)`` float32, as the maze's: the external wrench on the tool
``[fx, fy, fz, tx, ty, tz]`` (N, Nm; world frame, about the sensor point), then the peg tip's
position ``[px, py, pz]`` (m, world; the centre of its rounded end).

Action ``Box(4)`` float32 in physical units: ``dp_x, dp_y, dp_z`` in [-0.01, 0.01] m, the
setpoint's displacement from the measured tip (kept within a workspace box: 30 mm of the
hole's axis in the plane, 40 mm above the block), and ``k`` in [300, 1000] N/m, the translational
stiffness on all three axes (``K_t = k I``; the rotational stiffness holds the peg upright as in
the maze). Finite actions outside the bounds are clipped; NaN or infinite ones raise ValueError
before anything reaches the physics. The step is a third of the maze's: insertion needs
millimetres, and at 10 Hz 1 cm per step is 0.1 m/s.

Reward, in the paper's form (`maze.reward.compute_reward`): ``-400 * d`` per step with ``d`` the
distance from the tip to its position at the success depth on the hole's axis (``reward=
"progress"``: ``400 * (d_prev - d)``), ``-250`` on a force violation, ``+1000`` on success; the
energy and flow costs as in the maze. Constraints: the experiment config's (``agnostic``,
``eb<B>``, ``eb<B>-ef<F>``, ``ad<B>``...: force limit 40 N, tank budget, flow limit), checked at
every tick; an enforced violation ends the episode, the time limit (``max_steps``, default 200)
truncates it. ``info`` has the maze's entries and ``depth`` [m] (how far the peg's end is below
the block's top; negative above it) and ``lateral`` [m] (the peg axis' distance from the
hole's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from maze.config import ExperimentConfig
from maze.impedance_env import ImpedanceTaskEnv
from maze.reward import Reward
from maze.scene import Q_READY, TOOL_RADIUS, ArmScene, arm_spec
from maze.spaces import K_MAX, K_MIN, WINDUP_MAX, check_action, check_options
from passivity import AdaptiveEnergyTank, ImpedanceGains, TankMode, impedance_gains

ENV_ID = "PassivePegInHole-v0"

#: Largest setpoint displacement per decision along each axis [m].
DP_MAX = 0.01
ACTION_LOW = np.array([-DP_MAX, -DP_MAX, -DP_MAX, K_MIN], dtype=np.float32)
ACTION_HIGH = np.array([DP_MAX, DP_MAX, DP_MAX, K_MAX], dtype=np.float32)


@dataclass(frozen=True)
class PegLayout:
    """Geometry of the block and its hole (metres, world frame)."""

    center: tuple[float, float] = (0.50, 0.0)
    """World xy of the hole's axis."""
    table_z: float = 0.20
    """World height of the table top the block stands on."""
    block_half: float = 0.05
    """Half side of the square block."""
    block_height: float = 0.03
    """Height of the block (the hole goes through it)."""
    clearance: float = 0.0015
    """Gap between the peg and the hole's wall on each side."""
    chamfer: float = 0.002
    """Size of the 45-degree chamfer at the hole's rim."""
    success_depth: float = 0.015
    """Depth of the peg's end below the block's top that counts as inserted."""
    start_offset: float = 0.015
    """Largest distance of the start position's axis from the hole's."""
    start_height: float = 0.01
    """Height of the peg's end above the block's top at the start."""
    peg_radius: float = TOOL_RADIUS
    """Radius of the peg (the stick tool)."""
    workspace_half: float = 0.03
    """The setpoint stays within this distance of the hole's axis along x and y [m]."""
    workspace_height: float = 0.04
    """... and at most this high above the block's top (tip height) [m]."""

    def clip_setpoint(self, x: np.ndarray) -> np.ndarray:
        """`x` (a tip setpoint, world) within the workspace box over the hole: a policy
        exploring far from the block learns nothing, and a real cell has such limits too.
        The box has no floor: pressing down is what the block answers."""
        cx, cy = self.center
        w, top = self.workspace_half, self.top_z + self.peg_radius + self.workspace_height
        return np.array(
            [min(max(x[0], cx - w), cx + w), min(max(x[1], cy - w), cy + w), min(x[2], top)]
        )

    @property
    def top_z(self) -> float:
        return self.table_z + self.block_height

    @property
    def hole_half(self) -> float:
        """Half-width of the square hole."""
        return self.peg_radius + self.clearance

    @property
    def goal(self) -> np.ndarray:
        """The tip's position (the centre of the peg's rounded end) at the success depth."""
        return np.array([*self.center, self.top_z - self.success_depth + self.peg_radius])

    def depth(self, tip: np.ndarray) -> float:
        """How far the peg's end is below the block's top [m] (negative: above it)."""
        return float(self.top_z - (tip[2] - self.peg_radius))

    def lateral(self, tip: np.ndarray) -> float:
        """The peg axis' distance from the hole's axis in the plane [m]."""
        return float(math.hypot(tip[0] - self.center[0], tip[1] - self.center[1]))

    def inserted(self, tip: np.ndarray) -> bool:
        return self.depth(tip) >= self.success_depth and self.lateral(tip) < self.hole_half

    def walls(
        self,
    ) -> list[tuple[str, tuple[float, float, float], tuple[float, float, float], float]]:
        """The block's boxes: (name, centre [x, y, z] relative to the hole's axis at the table
        top, half sizes, rotation about the local y axis [rad]) per side of the hole, in the
        side's own frame (outward along +x); `build_peg_spec` turns each to its side."""
        a, w, h, c = self.hole_half, self.block_half, self.block_height, self.chamfer
        out = [
            # Below the chamfer: the full wall from the hole out.
            ("lower", ((a + w) / 2, 0.0, (h - c) / 2), ((w - a) / 2, w, (h - c) / 2), 0.0),
            # The top layer beside the chamfer.
            ("upper", ((a + c + w) / 2, 0.0, h - c / 2), ((w - a - c) / 2, w, c / 2), 0.0),
        ]
        # The chamfer: a thin box whose outer face runs from (a, h - c) to (a + c, h) at 45
        # degrees, filling the corner below that face.
        t = c / 4
        mid = np.array([a + c / 2, h - c / 2])
        n_out = np.array([-1.0, 1.0]) / math.sqrt(2.0)
        cx, cz = mid - n_out * t
        out.append(("chamfer", (cx, 0.0, cz), (c / math.sqrt(2.0), a + c, t), -math.pi / 4))
        return out


def build_peg_spec(layout: PegLayout | None = None) -> mujoco.MjSpec:
    """The peg-in-hole scene as an editable spec: the arm with its stick tool as the peg, the
    table and the block with its chamfered square hole."""
    lay = layout or PegLayout()
    spec = arm_spec("passive_peg_in_hole")
    world = spec.worldbody
    cx, cy = lay.center
    table = world.add_body(name="table", pos=[cx, cy, lay.table_z])
    table.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.16, 0.16, 0.01],
        pos=[0, 0, -0.01],
        rgba=[0.75, 0.68, 0.55, 1],
        friction=[0.4, 0.005, 0.0001],
    )
    for k in range(4):
        yaw = k * math.pi / 2
        cos, sin = math.cos(yaw), math.sin(yaw)
        for name, (x, y, z), half, pitch in lay.walls():
            quat = np.zeros(4)
            # Turn about z to the side, then tilt about the side's y axis (the chamfer).
            q_yaw = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
            q_pitch = np.array([math.cos(pitch / 2), 0, math.sin(pitch / 2), 0])
            mujoco.mju_mulQuat(quat, q_yaw, q_pitch)
            table.add_geom(
                name=f"block_{name}{k}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=list(half),
                pos=[x * cos - y * sin, x * sin + y * cos, z],
                quat=list(quat),
                rgba=[0.45, 0.5, 0.6, 1],
                friction=[0.3, 0.005, 0.0001],
            )
    gz = float(lay.goal[2])
    table.add_site(
        name="goal", pos=[0, 0, gz - lay.table_z], size=[0.003, 0, 0], rgba=[0.9, 0.2, 0.2, 0.6]
    )
    world.add_camera(name="overview", pos=[0.85, -0.35, 0.45], xyaxes=[0.7, 0.7, 0, -0.3, 0.3, 0.9])
    return spec


@dataclass
class PegScene(ArmScene):
    """The compiled peg-in-hole scene with the arm's indices."""

    layout: PegLayout = field(default_factory=PegLayout)


def build_peg_scene(layout: PegLayout | None = None) -> PegScene:
    layout = layout or PegLayout()
    return PegScene(build_peg_spec(layout).compile(), layout)


def action_space() -> gym.spaces.Box:
    """``Box(4)`` float32 in physical units: ``dp_x, dp_y, dp_z`` [m], ``k`` [N/m]."""
    return gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)


def observation_space(layout: PegLayout) -> gym.spaces.Box:
    """``Box(9)`` float32: the wrench (unbounded) then the tip, within 0.3 m of the hole's axis
    in the plane and between 0.05 m below the table and 0.3 m above it."""
    lo = np.full(9, -np.inf, dtype=np.float32)
    hi = np.full(9, np.inf, dtype=np.float32)
    cx, cy = layout.center
    lo[6:] = (cx - 0.3, cy - 0.3, layout.table_z - 0.05)
    hi[6:] = (cx + 0.3, cy + 0.3, layout.table_z + 0.3)
    return gym.spaces.Box(lo, hi, dtype=np.float32)


def validate_action(action: Any) -> np.ndarray:
    """The action as float64 ``(4,)`` clipped to the action space; ValueError naming it when it
    has the wrong size or a NaN / infinite entry (`maze.spaces.check_action`)."""
    return check_action(
        action,
        ACTION_LOW,
        ACTION_HIGH,
        "dp_x [m], dp_y [m], dp_z [m], k [N/m]",
        f"dp_x, dp_y, dp_z in [{-DP_MAX}, {DP_MAX}] m, k in [{K_MIN}, {K_MAX}] N/m",
    )


class PassivePegInHoleEnv(ImpedanceTaskEnv):
    """The peg-in-hole task; see the module docstring for spaces, reward and semantics."""

    def __init__(
        self,
        config: str | ExperimentConfig | dict[str, Any] = "agnostic",
        tank_mode: str | TankMode = TankMode.MONITOR,
        ticks_per_step: int = 100,
        max_steps: int = 200,
        reward: Reward = "distance",
        trace: bool = False,
        layout: PegLayout | None = None,
        render_mode: str | None = None,
        native_loop: bool | None = None,
        energy_cost: float = 0.0,
        budget_margin: float = 0.0,
        flow_cost: float = 0.0,
    ) -> None:
        exp = ExperimentConfig.parse(config).with_budget_margin(budget_margin)
        mode = TankMode.parse(tank_mode)
        self.reward_kind = check_options(
            ticks_per_step, max_steps, render_mode, reward, "measured", WINDUP_MAX, energy_cost,
            flow_cost,
        )  # fmt: skip
        self.energy_cost = float(energy_cost)
        self.flow_cost = float(flow_cost)
        scene = build_peg_scene(layout)
        self._init_core(
            scene, exp, mode, ticks_per_step, max_steps, trace, render_mode, native_loop
        )
        self.scene: PegScene = scene
        self.layout = scene.layout
        self.action_space = action_space()
        self.observation_space = observation_space(self.layout)
        self._q_ready = self._solve_ik(self._start(0.0, 0.0), Q_READY)

    def _start(self, dx: float, dy: float) -> np.ndarray:
        lay = self.layout
        z = lay.top_z + lay.start_height + lay.peg_radius
        return np.array([lay.center[0] + dx, lay.center[1] + dy, z])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        m, d, s = self.model, self.data, self.scene
        mujoco.mj_resetData(m, d)
        r = self.layout.start_offset * math.sqrt(self.np_random.uniform())
        phi = self.np_random.uniform(0.0, 2.0 * math.pi)
        start = self._start(r * math.cos(phi), r * math.sin(phi))
        if options and "start" in options:
            start = np.asarray(options["start"], dtype=float)
        d.qpos[s.arm_qpos] = self._solve_ik(start, self._q_ready, iters=60)
        mujoco.mj_forward(m, d)
        self._x_des = d.site_xpos[s.tip_site].copy()
        self._rot_des = d.site_xmat[s.tip_site].reshape(3, 3).copy()
        self._gains = impedance_gains(K_MIN, K_MIN, np.eye(3), kz=K_MIN)
        self._commanded = self._gains
        self._reset_tank()
        self._steps = 0
        self._energy_used = 0.0
        obs = self.observation()
        self._last_distance = self._distance(obs[6:])
        info = {
            "tool_pos": obs[6:].copy(),
            "wrench": obs[:6].copy(),
            "tank_energy": self.tank.total,
            "distance": self._last_distance,
            "depth": self.layout.depth(obs[6:]),
            "lateral": self.layout.lateral(obs[6:]),
            **self._tank_info(),
        }
        return obs, info

    def _distance(self, tip: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(tip, dtype=float) - self.layout.goal))

    def command(self, action: Any) -> ImpedanceGains:
        """Apply a physical action ``(dp_x, dp_y, dp_z [m], k [N/m])`` without advancing the
        physics, as ``step`` does before its ticks: the setpoint moves to the measured tip plus
        the displacement (orientation held), the commanded stiffness becomes ``k`` on every
        translational axis. A self-adaptive tank adapts to the largest contact force since the
        last command. Clipped to the action space, and the setpoint to the workspace box
        (`PegLayout.clip_setpoint`); ValueError for a wrong size or a NaN / infinite entry,
        and nothing changes. Returns the commanded gains."""
        self._require_reset("command")
        a = validate_action(action)
        self._x_des = self.layout.clip_setpoint(self.data.site_xpos[self.scene.tip_site] + a[:3])
        k = float(a[3])
        self._commanded = impedance_gains(k, k, np.eye(3), kz=k)
        if isinstance(self.tank, AdaptiveEnergyTank):
            self.tank.adapt(max(self._contact_force(), self._force_peak))
            self._force_peak = 0.0
        return self._commanded

    def _outcome(self, obs: np.ndarray) -> tuple[float, bool, dict[str, Any]]:
        """The distance to the inserted position, the insertion, and depth and lateral."""
        tip = obs[6:].astype(np.float64)
        extra = {"depth": self.layout.depth(tip), "lateral": self.layout.lateral(tip)}
        return self._distance(tip), self.layout.inserted(tip), extra


@dataclass
class SpiralInsert:
    """Scripted peg insertion by touch, in physical action units ``(dp_x, dp_y, dp_z, k)``: it
    does not know where the hole is. It lowers the peg until the F/T sensor feels the block,
    then searches along an outward Archimedean spiral around the touch point while pressing
    down lightly, until the peg drops by `drop` below the height where it touched; then it
    pushes straight down. Call `reset` at every episode start."""

    descend: float = 0.004
    """Downward step before the first touch and while searching [m]."""
    insert: float = 0.008
    """Downward step once the peg has dropped into the hole [m]."""
    pitch: float = 0.005
    """Radial growth of the spiral per turn [m]."""
    arc: float = 0.003
    """Arc length of the spiral per decision [m]."""
    touch_force: float = 2.0
    """Upward contact force that counts as touching the block [N]."""
    drop: float = 0.003
    """Fall below the touch height that counts as being in the hole [m]."""
    k_search: float = 500.0
    """Stiffness while descending and searching [N/m]."""
    k_insert: float = 800.0
    """Stiffness while inserting [N/m]."""

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.phase = "descend"
        self.touch: np.ndarray | None = None
        self.theta = 0.0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        tip = np.asarray(obs[6:9], dtype=float)
        fz = float(obs[2])
        if self.phase == "descend" and fz > self.touch_force:
            self.phase, self.touch = "search", tip.copy()
        if self.phase == "search" and self.touch is not None and tip[2] < self.touch[2] - self.drop:
            self.phase = "insert"
        if self.phase == "descend":
            return np.array([0.0, 0.0, -self.descend, self.k_search])
        if self.phase == "insert":
            return np.array([0.0, 0.0, -self.insert, self.k_insert])
        assert self.touch is not None
        # r = b theta with b = pitch / 2 pi; advance theta so the arc per step is ~constant.
        b = self.pitch / (2 * math.pi)
        r = max(b * self.theta, 1e-3)
        self.theta += self.arc / r
        r = b * self.theta
        target = self.touch[:2] + r * np.array([math.cos(self.theta), math.sin(self.theta)])
        dp = np.clip(target - tip[:2], -DP_MAX, DP_MAX)
        return np.array([dp[0], dp[1], -self.descend, self.k_search])

"""The env's 1 kHz tick loop (`TickLoop`): per tick the impedance law, the tank / passivity
layer, the constraint checks and one ``mj_step``, run for the ticks of one command. It runs in
the compiled kernel (``maze/kernel.c``, built by `maze.native`) when there is one, else in
Python (the reference; tests hold both equal)."""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import mujoco
import numpy as np

from maze import native
from maze.config import ExperimentConfig
from maze.scene import SceneModel
from passivity import (
    AdaptiveEnergyTank,
    EnergyTank,
    ImpedanceController,
    ImpedanceGains,
    TankMode,
)

_BODY = mujoco.mjtObj.mjOBJ_BODY
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_minimum, _maximum = np.minimum, np.maximum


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


class TickLoop:
    """The tick loop of one env: its model and data, its tank and constraint settings, and the
    native kernel with its argument struct when built (``native_loop``: None uses it where it
    can be built, False never, True insists: RuntimeError without it)."""

    def __init__(
        self,
        scene: SceneModel,
        data: mujoco.MjData,
        config: ExperimentConfig,
        tank: EnergyTank | AdaptiveEnergyTank,
        tank_mode: TankMode,
        controller: ImpedanceController,
        native_loop: bool | None = None,
    ) -> None:
        self.scene, self.model, self.data = scene, scene.model, data
        self.config, self.tank, self.tank_mode = config, tank, tank_mode
        self.controller = controller
        self.dt = float(self.model.opt.timestep)
        self._jac = np.zeros((6, self.model.nv))
        self._acc = np.zeros(6)
        self.kernel = native.load_kernel() if native_loop is not False else None
        if native_loop is True and self.kernel is None:
            raise RuntimeError("native_loop=True but the native tick loop could not be built")
        self._kstruct = self._kernel_struct()

    def _kernel_struct(self) -> native.Kernel:
        """The kernel's argument struct with the settings that hold for every command."""
        k, s, cfg = native.Kernel(), self.scene, self.config
        k.torque_limit[:] = s.torque_limit
        k.force_limit2 = cfg.force_limit**2
        k.enforce_f = "force" in cfg.enforce
        k.enforce_t = "tank" in cfg.enforce
        k.enforce_q = "flow" in cfg.enforce
        k.tip, k.tool_body = s.tip_site, s.tool_body
        k.ft_site, k.force_adr = s.ft_site, s.force_adr
        k.tool_mass, k.dt = s.tool_mass, self.dt
        return k

    def run(
        self,
        commanded: ImpedanceGains,
        held: ImpedanceGains,
        x_des: np.ndarray,
        rot_des: np.ndarray,
        n_ticks: int,
        trace: bool,
    ) -> tuple[StepStats, ImpedanceGains]:
        """Run `n_ticks` ticks towards the setpoint (`x_des`, `rot_des`) with the `commanded`
        gains, `held` the gains in force before (in filter mode the layer may keep them);
        returns the stats and the gains in force after. Stops early at the tick of an
        enforced violation; `trace` records the per-tick arrays."""
        if self.kernel is not None:
            return self._run_native(commanded, held, x_des, rot_des, n_ticks, trace)
        return self._run_python(commanded, held, x_des, rot_des, n_ticks, trace)

    def _run_native(
        self,
        commanded: ImpedanceGains,
        held: ImpedanceGains,
        x_des: np.ndarray,
        rot_des: np.ndarray,
        n_ticks: int,
        trace_on: bool,
    ) -> tuple[StepStats, ImpedanceGains]:
        """The loop of :meth:`_run_python`, in ``maze/kernel.c``."""
        assert self.kernel is not None
        m, d, s, k = self.model, self.data, self.scene, self._kstruct
        filt = self.tank_mode is TankMode.FILTER
        p = self.tank.params  # the bounds in force (adapted by an adaptive tank)
        k.energy, k.e_up, k.e_low, k.edot_low = self.tank.energy, p.e_up, p.e_low, p.edot_low
        k.filter = filt
        k6c, d6c = gain_blocks(commanded)
        k6h, d6h = gain_blocks(held)
        k.k6c[:], k.d6c[:] = k6c.ravel(), d6c.ravel()
        k.k6h[:], k.d6h[:] = k6h.ravel(), d6h.ravel()
        k.same = held is commanded or not filt
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], s.tip_site)
        k.nd[:] = self.controller.null_damping(self._jac[:, :7]).ravel()
        k.x_des[:] = x_des
        k.rd[:] = rot_des.ravel()
        trace = new_trace(n_ticks) if trace_on else None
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
        if self.kernel.run_ticks(m._address, d._address, ctypes.byref(k), n_ticks) != 0:
            raise MemoryError("native tick loop could not allocate its Jacobian")
        self.tank.energy = k.energy
        self.tank.overflow += k.overflow
        if k.ticks:
            last = self.tank.last
            last.alpha, last.alpha_flow, last.flow = k.last_alpha, k.last_alpha_flow, k.last_flow
            last.hold, last.intervened = bool(k.last_hold), bool(k.last_intervened)
            last.budget_violation, last.flow_violation = bool(k.last_budget), bool(k.last_flowv)
        # In filter mode the held gains stay in force until the layer lets the commanded ones
        # through (or they were the same gains).
        let_through = not filt or held is commanded or k.switched
        in_force = commanded if let_through else held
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
        return stats, in_force

    def _run_python(
        self,
        commanded: ImpedanceGains,
        held: ImpedanceGains,
        x_des: np.ndarray,
        rot_des: np.ndarray,
        n_ticks: int,
        trace_on: bool,
    ) -> tuple[StepStats, ImpedanceGains]:
        """The 1 kHz loop: impedance law, tank / passivity layer, constraint checks, mj_step.

        Per tick: Jacobian, twist, spring wrench for the commanded (and, while the layer holds
        it, the previous) stiffness, one tank tick, torque, one ``mj_step``, and the F/T check.
        Everything per decision (6x6 gains, the null-space damping matrix) is built once before
        the loop; the loop body is small NumPy products on preallocated arrays.

        One function on purpose: the loop body binds everything it uses to locals first and
        calls nothing of its own per tick, which is what keeps this fallback fast enough to
        train with, and it reads line by line beside its C twin ``run_ticks`` in
        ``maze/kernel.c``.
        """
        m, d, s = self.model, self.data, self.scene
        tank, tick_dt, cfg = self.tank, self.dt, self.config
        jac = self._jac
        jp, jr = jac[:3], jac[3:]
        ja = jac[:, :7]  # the arm's dofs come first in the model
        tip = s.tip_site
        x = d.site_xpos[tip]
        rot = d.site_xmat[tip]
        rd = rot_des
        qvel = d.qvel[:7]
        ctrl = d.ctrl[:7]
        lo, hi = -s.torque_limit, s.torque_limit
        force_limit2 = cfg.force_limit**2
        enforce_f = "force" in cfg.enforce
        enforce_t = "tank" in cfg.enforce
        enforce_q = "flow" in cfg.enforce
        filt = self.tank_mode is TankMode.FILTER
        trace = new_trace(n_ticks) if trace_on else None
        k6c, d6c = gain_blocks(commanded)
        k6h, d6h = gain_blocks(held)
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
        in_force = held if filt else commanded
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
        return stats, in_force


def new_trace(n_ticks: int) -> dict[str, np.ndarray]:
    """Per-tick trace arrays of one step (see ``trace=True``)."""
    return {
        "qvel": np.zeros((n_ticks, 7)),
        "tau": np.zeros((n_ticks, 7)),
        "tank_energy": np.zeros(n_ticks),
        "spring_power": np.zeros(n_ticks),
        "alpha": np.zeros(n_ticks),
    }


def gain_blocks(g: ImpedanceGains) -> tuple[np.ndarray, np.ndarray]:
    """6x6 block-diagonal stiffness and damping of a set of gains."""
    k6 = np.zeros((6, 6))
    d6 = np.zeros((6, 6))
    k6[:3, :3] = g.k_trans
    k6[3:, 3:] = g.k_rot
    d6[:3, :3] = g.d_trans
    d6[3:, 3:] = g.d_rot
    return k6, d6

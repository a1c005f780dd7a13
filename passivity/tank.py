"""Energy tank with a flow limit: the passivity layer of docs/design/CONTROL.md.

The tank stores the energy the virtual spring is allowed to give the robot. Per 1 ms tick the
spring delivers ``P_K = w_K . eta`` [W]; the tank flow is ``Edot_T = -P_K`` and ``dE = Edot_T dt``.

Three modes:

* ``off``     -- no tank is enforced (passivity-agnostic). The tank is still integrated, against
  the given parameters, so that energy can be logged.
* ``monitor`` -- the tank runs beside the controller and changes nothing; the budget constraint
  ``E_T + dE <= E_low`` and the flow constraint ``Edot_T < Edot_low`` are reported per tick.
* ``filter``  -- the passivity layer: stiffness hold, flow scaling and the empty-tank rule.

Energy the spring returns above ``E_up`` is not stored; the tank counts it in ``overflow`` until
:meth:`EnergyTank.settle` (which discards it here; the self-adaptive tank of
``passivity/adaptive.py`` banks it in its reserve).

Pure Python floats on purpose: this runs once per control tick, where NumPy scalars cost more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum


class TankMode(str, Enum):
    """How the tank acts on the controller."""

    OFF = "off"
    MONITOR = "monitor"
    FILTER = "filter"

    @classmethod
    def parse(cls, value: str | TankMode) -> TankMode:
        if isinstance(value, TankMode):
            return value
        try:
            return cls(value)
        except ValueError:
            allowed = ", ".join(m.value for m in cls)
            raise ValueError(f"tank_mode={value!r} is not one of: {allowed}") from None


@dataclass(frozen=True)
class TankParams:
    """Bounds of the energy tank."""

    e_up: float = 6.0
    """Upper bound E_up [J], also the initial energy and the energy budget theta_b; > 0."""
    e_low: float = 0.0
    """Lower bound E_low [J]; 0 <= E_low < E_up."""
    edot_low: float = -0.5
    """Flow limit Edot_low [W]; <= 0 (a negative number: the most the tank may drain per s).
    ``-inf`` disables the flow limit."""

    def __post_init__(self) -> None:
        for name in ("e_up", "e_low", "edot_low"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or math.isnan(v):
                raise ValueError(f"{name}={v!r} must be a real number")
        if not (math.isfinite(self.e_up) and self.e_up > 0):
            raise ValueError(f"e_up={self.e_up!r} J must be finite and > 0")
        if not (math.isfinite(self.e_low) and 0 <= self.e_low < self.e_up):
            raise ValueError(f"e_low={self.e_low!r} J must satisfy 0 <= e_low < e_up={self.e_up}")
        if not self.edot_low <= 0:
            raise ValueError(f"edot_low={self.edot_low!r} W must be <= 0 (or -inf for no limit)")


@dataclass
class TankTick:
    """What one tick of the tank decided (reused object: no allocation per tick)."""

    hold: bool = False
    """Filter: the previous stiffness is applied instead of the commanded one."""
    alpha: float = 1.0
    """Scale applied to the spring wrench (flow scaling times the empty-tank scale)."""
    alpha_flow: float = 1.0
    """Flow-scaling part of ``alpha`` alone; the damping term is scaled by it
    (docs/design/CONTROL.md)."""
    flow: float = 0.0
    """Tank flow Edot_T of the applied spring [W] (after scaling in filter mode)."""
    budget_violation: bool = False
    """Budget constraint ``E_T + dE <= E_low``. Off/monitor: with the commanded stiffness,
    unscaled. Filter: of what was applied (the tank fell under E_low), which the layer rules out."""
    flow_violation: bool = False
    """Flow constraint ``Edot_T < Edot_low``. Off/monitor: commanded; filter: applied."""
    intervened: bool = False
    """Filter: the layer changed the command this tick (hold or alpha < 1)."""


class EnergyTank:
    """The energy tank of docs/design/CONTROL.md in mode ``off``, ``monitor`` or ``filter``."""

    def __init__(self, params: TankParams, mode: TankMode | str = TankMode.MONITOR) -> None:
        self.params = params
        self.mode = TankMode.parse(mode)
        self.energy = params.e_up
        self.reserve = 0.0
        """Energy of the budget held outside the tank [J]: always 0 here (the adaptive tank of
        ``passivity/adaptive.py`` keeps one)."""
        self.overflow = 0.0
        """Energy the spring returned above ``E_up`` since the last :meth:`settle` [J]."""
        self.last = TankTick()

    def reset(self) -> None:
        self.energy = self.params.e_up
        self.overflow = 0.0
        self.last = TankTick()

    @property
    def total(self) -> float:
        """Energy left of the budget [J]: the tank plus its reserve (here the tank alone)."""
        return self.energy + self.reserve

    def settle(self) -> None:
        """End of a batch of ticks: the energy returned above ``E_up`` is discarded."""
        self.overflow = 0.0

    def tick(self, p_cmd: float, p_hold: float, dt: float) -> TankTick:
        """Advance the tank by one control tick.

        Args:
            p_cmd: spring power ``w_K . eta`` [W] with the commanded stiffness.
            p_hold: spring power with the previously applied stiffness (equal to ``p_cmd`` when
                the stiffness did not change); only used in ``filter`` mode.
            dt: tick length [s].

        Returns the (reused) :class:`TankTick`; ``alpha`` is 1 unless in ``filter`` mode.
        """
        p = self.params
        e = self.energy
        t = self.last
        flow_cmd = -p_cmd
        t.budget_violation = e + flow_cmd * dt <= p.e_low
        t.flow_violation = flow_cmd < p.edot_low
        if self.mode is not TankMode.FILTER:
            t.hold = t.intervened = False
            t.alpha = t.alpha_flow = 1.0
            t.flow = flow_cmd
            e_next = e + flow_cmd * dt
            if e_next > p.e_up:
                self.overflow += e_next - p.e_up
                e_next = p.e_up
            self.energy = e_next
            return t

        # 1. Stiffness hold: on a tank the new stiffness would empty, keep whichever of the new
        #    and the previous stiffness drains less (a decrease is always applied).
        flow = flow_cmd
        t.hold = False
        if t.budget_violation and p_hold < p_cmd:
            t.hold = True
            flow = -p_hold
        # 2. Flow scaling: the scaled spring power is exactly the limit.
        alpha = p.edot_low / flow if flow < p.edot_low else 1.0
        t.alpha_flow = alpha
        # 3. Empty tank: scale the spring further so that the tank lands on E_low.
        de = alpha * flow * dt
        if e + de < p.e_low:
            room = e - p.e_low
            alpha = alpha * (room / -de) if room > 0.0 else 0.0
            de = alpha * flow * dt
            # Rounding must never put the tank under its bound.
            e_next = max(e + de, p.e_low)
        else:
            e_next = e + de
        t.alpha = alpha
        t.flow = alpha * flow
        t.intervened = t.hold or alpha < 1.0
        # What was applied, checked against the constraints (tolerance: float rounding only).
        t.budget_violation = e_next < p.e_low
        t.flow_violation = t.flow < p.edot_low - 1e-9 * (1.0 - p.edot_low)
        # 4. Energy above the bound is not stored.
        if e_next > p.e_up:
            self.overflow += e_next - p.e_up
            e_next = p.e_up
        self.energy = e_next
        return t

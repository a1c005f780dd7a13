"""Self-adaptive energy tank: level and flow limit that follow contact, inside an outer budget.

docs/design/ADAPTIVE_TANK.md has the design and the guarantee. In short:

* the **outer** tank is the fixed one of ``eb<B>-ef<F>``: budget ``B`` [J] (the energy left of
  it is ``total``), lower bound ``E_low``, flow bound ``Edot_out`` [W];
* the tank the per-tick rules of :class:`passivity.EnergyTank` act on (the *working* tank,
  ``energy``) has an adapted upper level ``E_up(t)`` and flow limit ``Edot_low(t)``, within
  ``E_low < level_free <= E_up(t) <= B`` and ``Edot_out <= Edot_low(t) <= edot_free < 0``;
  what the budget holds beyond the working tank is the ``reserve``;
* at every policy decision (:meth:`AdaptiveEnergyTank.adapt`) a contact measure ``c`` in [0, 1]
  is taken from the measured contact force, with a decaying memory; the level and the flow
  limit go linearly from their free-space values (``c = 0``: tight) to the outer ones
  (``c = 1``: the fixed tank), and the budget is split again into working tank
  ``min(E_up(t), total)`` and reserve. Adapting moves energy between the two and never changes
  ``total``; energy the spring returns above the level is banked in the reserve while the
  outer tank has room (``total <= B``), the rest is discarded.

So the net work of the spring over an episode is at most ``B - E_low``, whatever the adaptation
does, and within one decision it is at most the level of that decision. Pure Python floats, as
``passivity/tank.py``; the adaptation runs once per decision, never per tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from passivity.tank import EnergyTank, TankMode, TankParams, TankTick

#: Default free-space level above E_low [J]: the most one decision may take from the tank in free
#: space. A trained maze policy draws 0.17 J per decision at the median and 0.35 J at most, uniform
#: random actions 0.08 J at the median (docs/design/ADAPTIVE_TANK.md, "Defaults"): at 0.2 J an
#: ordinary move fits and the largest ones are cut. (At 0.02 J nearly every step of a training
#: run with the budget enforced broke it: 1,029 of 1,029 episodes ended in 1,346 steps.)
LEVEL_FREE = 0.2
#: Default free-space flow limit as a fraction of the outer flow bound.
FLOW_RATIO = 0.5
#: Default contact force [N] at or below which the tool counts as in free space (c = 0), and at
#: or above which as in full contact (c = 1).
FORCE_FREE, FORCE_CONTACT = 2.0, 6.0
#: Default decay of the contact measure per decision.
MEMORY = 0.5


def _real(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite real number")
    return float(value)


@dataclass(frozen=True)
class AdaptiveTankParams:
    """The adaptation rule of :class:`AdaptiveEnergyTank` (the outer tank is a
    :class:`TankParams` given beside it)."""

    level_free: float
    """Level ``E_up`` in free space [J]; ``E_low < level_free <= B``."""
    edot_free: float
    """Flow limit ``Edot_low`` in free space [W]; ``Edot_out <= edot_free < 0``."""
    force_free: float = FORCE_FREE
    """Contact force [N] at or below which the tool is in free space; >= 0."""
    force_contact: float = FORCE_CONTACT
    """Contact force [N] at or above which the tool is in full contact; > force_free."""
    memory: float = MEMORY
    """Decay of the contact measure per decision, in [0, 1): ``c <- max(ramp(f), memory c)``."""

    def __post_init__(self) -> None:
        for name in ("level_free", "edot_free", "force_free", "force_contact", "memory"):
            _real(name, getattr(self, name))
        if not self.level_free > 0:
            raise ValueError(f"level_free={self.level_free!r} J must be > 0")
        if not self.edot_free < 0:
            raise ValueError(f"edot_free={self.edot_free!r} W must be < 0")
        if not 0 <= self.force_free < self.force_contact:
            raise ValueError(
                f"force_free={self.force_free!r} N and force_contact={self.force_contact!r} N "
                "must satisfy 0 <= force_free < force_contact"
            )
        if not 0 <= self.memory < 1:
            raise ValueError(f"memory={self.memory!r} must be in [0, 1)")

    @classmethod
    def for_outer(cls, outer: TankParams, **values: float) -> AdaptiveTankParams:
        """The rule for the outer tank ``outer``, with the defaults for what ``values`` does not
        set: ``level_free = min(E_low + LEVEL_FREE, B)``, ``edot_free = FLOW_RATIO * Edot_out``."""
        unknown = set(values) - {
            "level_free",
            "edot_free",
            "force_free",
            "force_contact",
            "memory",
        }
        if unknown:
            raise ValueError(
                f"unknown adaptive keys {sorted(unknown)}; allowed: edot_free, force_contact, "
                "force_free, level_free, memory"
            )
        if not math.isfinite(outer.edot_low):
            raise ValueError(
                f"edot_low={outer.edot_low!r} W: an adaptive tank needs a finite outer flow bound"
            )
        values.setdefault("level_free", min(outer.e_low + LEVEL_FREE, outer.e_up))
        values.setdefault("edot_free", FLOW_RATIO * outer.edot_low)
        rule = cls(**values)
        rule.check(outer)
        return rule

    def check(self, outer: TankParams) -> None:
        """ValueError unless the rule stays inside the outer tank ``outer``."""
        if not math.isfinite(outer.edot_low):
            raise ValueError(
                f"edot_low={outer.edot_low!r} W: an adaptive tank needs a finite outer flow bound"
            )
        if not outer.e_low < self.level_free <= outer.e_up:
            raise ValueError(
                f"level_free={self.level_free!r} J must satisfy e_low={outer.e_low} < level_free "
                f"<= e_up={outer.e_up} (the outer budget)"
            )
        if not outer.edot_low <= self.edot_free:
            raise ValueError(
                f"edot_free={self.edot_free!r} W must satisfy edot_low={outer.edot_low} <= "
                "edot_free < 0 (no looser than the outer flow bound)"
            )

    def ramp(self, force: float) -> float:
        """Contact measure of one force reading [N], in [0, 1] (NaN counts as free space)."""
        if not force > self.force_free:
            return 0.0
        if force >= self.force_contact:
            return 1.0
        return (force - self.force_free) / (self.force_contact - self.force_free)

    def limits(self, contact: float, outer: TankParams) -> tuple[float, float]:
        """``(E_up, Edot_low)`` at the contact measure ``contact`` in [0, 1]: linear from
        ``(level_free, edot_free)`` at 0 to the outer ``(B, Edot_out)`` at 1, clamped to them."""
        c = min(max(contact, 0.0), 1.0)
        level = min(self.level_free + c * (outer.e_up - self.level_free), outer.e_up)
        flow = max(self.edot_free + c * (outer.edot_low - self.edot_free), outer.edot_low)
        return level, flow

    def to_dict(self) -> dict[str, float]:
        return {
            "level_free": self.level_free,
            "edot_free": self.edot_free,
            "force_free": self.force_free,
            "force_contact": self.force_contact,
            "memory": self.memory,
        }


class AdaptiveEnergyTank(EnergyTank):
    """An :class:`EnergyTank` whose level and flow limit adapt at each decision inside the outer
    tank ``outer`` (docs/design/ADAPTIVE_TANK.md).

    ``params`` is the working tank in force (adapted ``e_up`` and ``edot_low``), ``energy`` its
    energy, ``reserve`` the rest of the budget, ``total = energy + reserve <= outer.e_up``.
    :meth:`tick` is the fixed tank's, against ``params``.
    """

    def __init__(
        self,
        outer: TankParams,
        rule: AdaptiveTankParams,
        mode: TankMode | str = TankMode.MONITOR,
    ) -> None:
        rule.check(outer)
        self.outer = outer
        self.rule = rule
        self.contact = 0.0
        """Contact measure of the last decision, in [0, 1]."""
        level, flow = rule.limits(0.0, outer)
        super().__init__(TankParams(level, outer.e_low, flow), mode)
        self.reserve = outer.e_up - self.energy

    def reset(self, force: float = 0.0) -> None:
        """Full budget ``B``, split for the contact measure of ``force`` [N] (no memory)."""
        self.energy, self.reserve, self.overflow = self.outer.e_up, 0.0, 0.0
        self.contact = 0.0
        self.last = TankTick()
        self.adapt(force)

    def adapt(self, force: float) -> tuple[float, float]:
        """One decision: contact measure from ``force`` [N] (the largest contact force measured
        since the last decision), new level and flow limit, the budget split again.
        Returns the new ``(E_up, Edot_low)``."""
        self.settle()
        rule, outer = self.rule, self.outer
        self.contact = max(rule.ramp(force), rule.memory * self.contact)
        level, flow = rule.limits(self.contact, outer)
        p = self.params
        if level != p.e_up or flow != p.edot_low:
            self.params = TankParams(level, outer.e_low, flow)
        # Move, never create: the working tank takes what the level allows of the total.
        total = self.energy + self.reserve
        self.energy = min(level, total)
        self.reserve = total - self.energy
        return level, flow

    def settle(self) -> None:
        """End of a batch of ticks: bank the energy returned above the level in the reserve, as
        far as the outer tank has room (``total <= B``); discard the rest."""
        if self.overflow > 0.0:
            self.reserve = max(
                self.reserve, min(self.reserve + self.overflow, self.outer.e_up - self.energy)
            )
        self.overflow = 0.0

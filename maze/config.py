"""Experiment configurations: which constraints are enforced and the tank they use.

Names (docs/design/CONTROL.md): ``agnostic`` (force constraint only), ``eb<B>`` (force + budget,
``E_up = B`` J), ``eb<B>-ef<F>`` (force + budget + flow, ``Edot_low = -F/10`` W).
A value a name does not set takes the deployment default (``E_up`` 6 J, ``Edot_low`` -0.5 W):
the tank always runs, so violations are measured in every configuration, enforced or not.

``ad<B>`` and ``ad<B>-ef<F>`` are their self-adaptive twins (docs/design/ADAPTIVE_TANK.md): the
same constraints, with ``B`` and ``-F/10`` as the *outer* budget and flow bound (``tank``), and a
tank level and flow limit that adapt to contact inside them (``adaptive``).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from passivity import AdaptiveTankParams, TankParams

#: Deployment defaults of the passivity layer.
DEPLOY_E_UP = 6.0
DEPLOY_EDOT_LOW = -0.5
#: Force constraint |f| > FORCE_LIMIT [N] at the F/T sensor.
FORCE_LIMIT = 40.0

CONSTRAINTS = ("force", "tank", "flow")
#: The constraint types whose violations the env measures (``info["violations"]``), in the order
#: every record, table and figure lists them: the same names as CONSTRAINTS.
VIOLATION_TYPES = CONSTRAINTS
_NAME = re.compile(r"^(eb|ad)(\d+(?:\.\d+)?)(?:-ef(\d+(?:\.\d+)?))?$")
_ALLOWED_NAMES = (
    "'agnostic', 'eb<B>' (budget B J > 0, e.g. eb8), 'eb<B>-ef<F>' (flow limit -F/10 W, "
    "e.g. eb8-ef7), or their self-adaptive twins 'ad<B>' and 'ad<B>-ef<F>' (e.g. ad8-ef7)"
)


@dataclass(frozen=True)
class ExperimentConfig:
    """Constraint settings of one experiment."""

    name: str = "agnostic"
    """Experiment name (``agnostic``, ``eb<B>``, ``eb<B>-ef<F>``, ``ad<B>``, ``ad<B>-ef<F>`` or
    ``custom``)."""
    tank: TankParams = field(default_factory=lambda: TankParams(DEPLOY_E_UP, 0.0, DEPLOY_EDOT_LOW))
    """Tank bounds used for measuring and, in filter mode, for filtering; with ``adaptive``, the
    outer tank (budget and flow bound) the adapted level and flow limit stay within."""
    enforce: frozenset[str] = frozenset({"force"})
    """Constraints whose violation terminates the episode (subset of force, tank, flow)."""
    force_limit: float = FORCE_LIMIT
    """Force constraint threshold [N]; > 0."""
    adaptive: AdaptiveTankParams | None = None
    """The self-adaptive tank's rule (docs/design/ADAPTIVE_TANK.md), or None for a fixed tank."""

    def __post_init__(self) -> None:
        bad = set(self.enforce) - set(CONSTRAINTS)
        if bad:
            raise ValueError(f"enforce={sorted(bad)} not in allowed constraints {CONSTRAINTS}")
        if not (
            isinstance(self.force_limit, (int, float))
            and math.isfinite(self.force_limit)
            and self.force_limit > 0
        ):
            raise ValueError(f"force_limit={self.force_limit!r} N must be finite and > 0")
        if self.adaptive is not None:
            if not isinstance(self.adaptive, AdaptiveTankParams):
                raise ValueError(
                    f"adaptive={self.adaptive!r} must be an AdaptiveTankParams or None"
                )
            self.adaptive.check(self.tank)

    @classmethod
    def parse(cls, config: str | ExperimentConfig | dict[str, Any]) -> ExperimentConfig:
        """From a name, an instance, or explicit values ``{"e_up": J, "edot_low": W, "e_low": J,
        "enforce": [...], "force_limit": N, "adaptive": {...}}`` (``adaptive``, optional: the
        keys of :class:`passivity.AdaptiveTankParams`, any of them, ``{}`` for the defaults;
        ``e_up`` and ``edot_low`` are then the outer budget and flow bound)."""
        if isinstance(config, ExperimentConfig):
            return config
        if isinstance(config, dict):
            allowed = {"name", "e_up", "e_low", "edot_low", "enforce", "force_limit", "adaptive"}
            unknown = set(config) - allowed
            if unknown:
                raise ValueError(
                    f"unknown config keys {sorted(unknown)}; allowed: {sorted(allowed)}"
                )
            tank = TankParams(
                float(config.get("e_up", DEPLOY_E_UP)),
                float(config.get("e_low", 0.0)),
                float(config.get("edot_low", DEPLOY_EDOT_LOW)),
            )
            adaptive = config.get("adaptive")
            if adaptive is not None:
                if not isinstance(adaptive, dict):
                    raise ValueError(
                        f"adaptive={adaptive!r} must be a dict of AdaptiveTankParams values "
                        "(level_free, edot_free, force_free, force_contact, memory) or None"
                    )
                adaptive = AdaptiveTankParams.for_outer(tank, **adaptive)
            return cls(
                name=str(config.get("name", "custom")),
                tank=tank,
                enforce=frozenset(config.get("enforce", ("force",))),
                force_limit=float(config.get("force_limit", FORCE_LIMIT)),
                adaptive=adaptive,
            )
        if not isinstance(config, str):
            raise ValueError(f"config={config!r} must be a name, a dict or an ExperimentConfig")
        name = config.strip().lower()
        if name == "agnostic":
            return cls(name=name)
        match = _NAME.match(name)
        if not match:
            raise ValueError(
                f"config={config!r} is not an experiment name; allowed: {_ALLOWED_NAMES}"
            )
        family = match.group(1)
        e_up = float(match.group(2))
        if e_up <= 0:
            raise ValueError(f"config={config!r}: budget {e_up} J must be > 0")
        if match.group(3) is None:
            tank = TankParams(e_up, 0.0, DEPLOY_EDOT_LOW)
            enforce = frozenset({"force", "tank"})
        else:
            flow = float(match.group(3))
            if flow <= 0:
                raise ValueError(f"config={config!r}: flow limit {flow}/10 W must be > 0")
            tank = TankParams(e_up, 0.0, -flow / 10.0)
            enforce = frozenset(CONSTRAINTS)
        adaptive = AdaptiveTankParams.for_outer(tank) if family == "ad" else None
        return cls(name=name, tank=tank, enforce=enforce, adaptive=adaptive)

    def with_budget_margin(self, margin: float) -> ExperimentConfig:
        """The same config with the budget's lower bound raised by ``margin`` of the budget
        (``e_low + margin * (e_up - e_low)``), where the budget is enforced and the tank fixed;
        otherwise unchanged. Training against it leaves the deployed budget that much slack:
        the task policy does not see the tank, so a policy trained at the budget's edge breaks
        it in about half the episodes of a model test under the budget itself."""
        if isinstance(margin, bool) or not (
            isinstance(margin, (int, float)) and math.isfinite(margin) and 0 <= margin < 1
        ):
            raise ValueError(f"budget_margin={margin!r} must be a share of the budget in [0, 1)")
        if margin == 0 or "tank" not in self.enforce or self.adaptive is not None:
            return self
        t = self.tank
        tank = TankParams(t.e_up, t.e_low + margin * (t.e_up - t.e_low), t.edot_low)
        return dataclasses.replace(self, tank=tank)

    def to_dict(self) -> dict[str, Any]:
        """Plain values; ``ExperimentConfig.parse`` of the result gives an equal config. The key
        ``adaptive`` is there only for an adaptive tank."""
        out: dict[str, Any] = {
            "name": self.name,
            "e_up": self.tank.e_up,
            "e_low": self.tank.e_low,
            "edot_low": self.tank.edot_low,
            "enforce": sorted(self.enforce),
            "force_limit": self.force_limit,
        }
        if self.adaptive is not None:
            out["adaptive"] = self.adaptive.to_dict()
        return out


def config_order(names: Iterable[str]) -> list[str]:
    """Distinct experiment names in the paper's order: agnostic first, then by budget, and for
    one budget without a flow limit first, then from the loosest flow limit to the tightest;
    each self-adaptive config (``ad...``) right after its fixed twin (``eb...``, same outer
    budget and flow). Names that are not experiment names come last, sorted."""

    def key(name: str) -> tuple[int, float, float, int, str]:
        try:
            cfg = ExperimentConfig.parse(name)
        except ValueError:
            return (2, 0.0, 0.0, 0, name)
        if name == "agnostic":
            return (0, 0.0, 0.0, 0, name)
        flow = -cfg.tank.edot_low if "flow" in cfg.enforce else math.inf
        return (1, cfg.tank.e_up, -flow, cfg.adaptive is not None, name)

    return sorted(set(names), key=key)

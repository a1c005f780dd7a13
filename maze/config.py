"""Experiment configurations: which constraints are enforced and the tank they use.

Names (docs/design/CONTROL.md): ``agnostic`` (force constraint only), ``eb<B>`` (force + budget,
``E_up = B`` J), ``eb<B>-ef<F>`` (force + budget + flow, ``Edot_low = -F/10`` W).
A value a name does not set takes the deployment default (``E_up`` 6 J, ``Edot_low`` -0.5 W):
the tank always runs, so violations are measured in every configuration, enforced or not.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from passivity import TankParams

#: Deployment defaults of the passivity layer.
DEPLOY_E_UP = 6.0
DEPLOY_EDOT_LOW = -0.5
#: Force constraint |f| > FORCE_LIMIT [N] at the F/T sensor.
FORCE_LIMIT = 40.0

CONSTRAINTS = ("force", "tank", "flow")
#: The constraint types whose violations the env measures (``info["violations"]``), in the order
#: every record, table and figure lists them: the same names as CONSTRAINTS.
VIOLATION_TYPES = CONSTRAINTS
_NAME = re.compile(r"^eb(\d+(?:\.\d+)?)(?:-ef(\d+(?:\.\d+)?))?$")


@dataclass(frozen=True)
class ExperimentConfig:
    """Constraint settings of one experiment."""

    name: str = "agnostic"
    """Experiment name (``agnostic``, ``eb<B>``, ``eb<B>-ef<F>`` or ``custom``)."""
    tank: TankParams = field(default_factory=lambda: TankParams(DEPLOY_E_UP, 0.0, DEPLOY_EDOT_LOW))
    """Tank bounds used for measuring and, in filter mode, for filtering."""
    enforce: frozenset[str] = frozenset({"force"})
    """Constraints whose violation terminates the episode (subset of force, tank, flow)."""
    force_limit: float = FORCE_LIMIT
    """Force constraint threshold [N]; > 0."""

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

    @classmethod
    def parse(cls, config: str | ExperimentConfig | dict[str, Any]) -> ExperimentConfig:
        """From a name, an instance, or explicit values
        ``{"e_up": J, "edot_low": W, "e_low": J, "enforce": [...], "force_limit": N}``."""
        if isinstance(config, ExperimentConfig):
            return config
        if isinstance(config, dict):
            allowed = {"name", "e_up", "e_low", "edot_low", "enforce", "force_limit"}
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
            return cls(
                name=str(config.get("name", "custom")),
                tank=tank,
                enforce=frozenset(config.get("enforce", ("force",))),
                force_limit=float(config.get("force_limit", FORCE_LIMIT)),
            )
        if not isinstance(config, str):
            raise ValueError(f"config={config!r} must be a name, a dict or an ExperimentConfig")
        name = config.strip().lower()
        if name == "agnostic":
            return cls(name=name)
        match = _NAME.match(name)
        if not match:
            raise ValueError(
                f"config={config!r} is not an experiment name; allowed: 'agnostic', "
                "'eb<B>' (budget B J > 0, e.g. eb8) or 'eb<B>-ef<F>' (flow limit -F/10 W, "
                "e.g. eb8-ef7)"
            )
        e_up = float(match.group(1))
        if e_up <= 0:
            raise ValueError(f"config={config!r}: budget {e_up} J must be > 0")
        if match.group(2) is None:
            return cls(
                name=name,
                tank=TankParams(e_up, 0.0, DEPLOY_EDOT_LOW),
                enforce=frozenset({"force", "tank"}),
            )
        flow = float(match.group(2))
        if flow <= 0:
            raise ValueError(f"config={config!r}: flow limit {flow}/10 W must be > 0")
        return cls(
            name=name, tank=TankParams(e_up, 0.0, -flow / 10.0), enforce=frozenset(CONSTRAINTS)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "e_up": self.tank.e_up,
            "e_low": self.tank.e_low,
            "edot_low": self.tank.edot_low,
            "enforce": sorted(self.enforce),
            "force_limit": self.force_limit,
        }


def config_order(names: Iterable[str]) -> list[str]:
    """Distinct experiment names in the paper's order: agnostic first, then by budget, and for
    one budget without a flow limit first, then from the loosest flow limit to the tightest.
    Names that are not experiment names come last, sorted."""

    def key(name: str) -> tuple[int, float, float, str]:
        try:
            cfg = ExperimentConfig.parse(name)
        except ValueError:
            return (2, 0.0, 0.0, name)
        if name == "agnostic":
            return (0, 0.0, 0.0, name)
        flow = -cfg.tank.edot_low if "flow" in cfg.enforce else math.inf
        return (1, cfg.tank.e_up, -flow, name)

    return sorted(set(names), key=key)

"""Hyperparameters of the safe-RL agent (SAC task policy, safety critic, recovery policy).

One frozen dataclass, paper defaults. Everything the networks need to rebuild themselves
from a checkpoint lives here, including the observation normalisation.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from learner.precision import PRECISIONS

# Default observation layout of the maze env: wrench [fx, fy, fz, tx, ty, tz], tool [px, py, pz].
_DEFAULT_OBS_DIM = 9
_WRENCH_IDX = (0, 1, 2, 3, 4, 5)


@dataclass(frozen=True)
class AgentConfig:
    """Hyperparameters of one agent; paper values unless a field says otherwise."""

    obs_dim: int = _DEFAULT_OBS_DIM
    """Length of the observation vector the agent receives."""
    act_dim: int = 4
    """Length of the action vector; actions are normalised to [-1, 1] in the learner."""
    task_obs_idx: tuple[int, ...] | None = None
    """Observation entries the task policy and its critics see; None means all of them."""
    risk_obs_idx: tuple[int, ...] = _WRENCH_IDX
    """Observation entries the safety critic and recovery policy see (wrench by default)."""
    obs_offset: tuple[float, ...] | None = None
    """Per-entry offset subtracted inside the networks, length obs_dim; None means zeros."""
    obs_scale: tuple[float, ...] | None = None
    """Per-entry divisor applied after the offset, length obs_dim, > 0; None means ones."""
    hidden: int = 256
    """Width of both hidden layers of every network."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics, alpha, safety critic and recovery policy."""
    gamma: float = 0.9
    """Reward discount factor."""
    tau: float = 0.005
    """Polyak rate of the task critics' targets."""
    batch_size: int = 256
    """Default minibatch size for task and risk updates."""
    autotune_alpha: bool = True
    """Learn the entropy coefficient towards target_entropy; False keeps alpha fixed."""
    alpha: float = 0.2
    """Entropy coefficient: initial value when auto-tuned, the constant otherwise."""
    target_entropy: float | None = None
    """Entropy target for alpha tuning; None means -act_dim."""
    gamma_safe: float = 0.85
    """Discount of the safety critic (discounted probability of a future violation)."""
    tau_safe: float = 2e-4
    """Polyak rate of the safety critic's target (reference maze value)."""
    eps_risk: float = 0.65
    """Risk threshold above which the recovery action replaces the task action."""
    violation_fraction: float = 0.3
    """Share of each risk batch drawn from violating transitions (when any exist)."""
    reward_scale: float = 1.0
    """Factor on rewards in the critic targets (SAC is sensitive to the reward scale relative
    to the entropy term); the policy it converges to is the same for any positive factor."""
    use_recovery: bool = True
    """Switch to the recovery policy on risky actions; False gives plain SAC (ablation)."""
    algorithm: str = "recovery-rl"
    """Which learner: "recovery-rl" (`learner.Agent`: SAC with safety critic and recovery
    policy; plain SAC with use_recovery=False) or "sac-lag" (`learner.lagrangian`: SAC with
    one cost critic and one PID Lagrange multiplier per constraint; use_recovery is False)."""
    constraints: tuple[str, ...] = ()
    """sac-lag: names of the constrained costs, one cost critic and multiplier each (the
    maze's enforced ones of force, tank, flow); empty for recovery-rl."""
    cost_limit: float = 0.0
    """sac-lag: allowed mean episode cost of each constraint, the PID rule's set point."""
    lagrange_kp: float = 1.0
    """sac-lag: proportional gain of the PID multiplier rule."""
    lagrange_ki: float = 0.1
    """sac-lag: integral gain (the integral of the cost error is clamped at >= 0)."""
    lagrange_kd: float = 0.0
    """sac-lag: derivative gain, on the rise of the episode cost only."""
    lagrange_window: int = 10
    """sac-lag: finished training episodes per PID step (their mean cost is the measured J_c)."""
    task_replay_capacity: int = 1_000_000
    """Capacity of the task replay buffer the learner builds."""
    risk_replay_capacity: int = 1_000_000
    """Capacity of the risk replay buffer the learner builds."""
    device: str = "cpu"
    """Torch device of the networks and optimisers, e.g. "cpu" or "cuda:0"."""
    precision: str = "fp32"
    """The update's hidden-layer products: "fp32", "bf16" (fp32 accumulation, fp32 master
    weights and optimiser state) or "auto" (bf16 where the device runs it faster);
    `learner.precision`. Acting and checkpoints are fp32 in every mode."""
    seed: int = 0
    """Seed of network initialisation, action sampling and update noise."""

    def __post_init__(self) -> None:
        # Resolve the None defaults here so every stored config is explicit and JSON-stable.
        set_ = object.__setattr__  # the dataclass is frozen; __post_init__ may still normalise
        _check_int(self, "obs_dim", minimum=1)
        _check_int(self, "act_dim", minimum=1)
        task_idx = range(self.obs_dim) if self.task_obs_idx is None else self.task_obs_idx
        set_(self, "task_obs_idx", _check_indices(self, "task_obs_idx", task_idx))
        set_(self, "risk_obs_idx", _check_indices(self, "risk_obs_idx", self.risk_obs_idx))
        offset = [0.0] * self.obs_dim if self.obs_offset is None else self.obs_offset
        scale = [1.0] * self.obs_dim if self.obs_scale is None else self.obs_scale
        set_(self, "obs_offset", _check_vector(self, "obs_offset", offset, positive=False))
        set_(self, "obs_scale", _check_vector(self, "obs_scale", scale, positive=True))
        _check_int(self, "hidden", minimum=1)
        _check_int(self, "batch_size", minimum=1)
        _check_int(self, "task_replay_capacity", minimum=1)
        _check_int(self, "risk_replay_capacity", minimum=1)
        _check_int(self, "seed", minimum=0)
        _check_bool(self, "autotune_alpha")
        _check_bool(self, "use_recovery")
        _check_algorithm(self)
        _check_range(self, "lr", 0.0, math.inf, "0 < lr")
        _check_range(self, "gamma", 0.0, 1.0, "0 < gamma < 1")
        _check_range(self, "tau", 0.0, 1.0, "0 < tau <= 1", hi_closed=True)
        _check_range(self, "alpha", 0.0, math.inf, "0 < alpha")
        _check_range(self, "reward_scale", 0.0, math.inf, "0 < reward_scale")
        _check_range(self, "gamma_safe", 0.0, 1.0, "0 < gamma_safe < 1")
        _check_range(self, "tau_safe", 0.0, 1.0, "0 < tau_safe <= 1", hi_closed=True)
        _check_range(self, "eps_risk", 0.0, 1.0, "0 < eps_risk < 1")
        _check_range(
            self, "violation_fraction", 0.0, 1.0, "0 <= violation_fraction < 1", lo_closed=True
        )
        if self.target_entropy is None:
            set_(self, "target_entropy", -float(self.act_dim))
        else:
            _check_range(self, "target_entropy", -math.inf, math.inf, "a finite number")
        if self.precision not in PRECISIONS:
            raise _fail("precision", self.precision, f"one of {list(PRECISIONS)}")
        if not isinstance(self.device, str) or not self.device:
            raise ValueError(
                f"AgentConfig.device={self.device!r} is invalid; expected a torch device string "
                "such as 'cpu' or 'cuda'"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists); from_dict() inverts it exactly."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AgentConfig:
        """Build a config from to_dict() output; unknown keys are an error, missing ones default."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"AgentConfig.from_dict: unknown field(s) {unknown}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**kwargs)


ALGORITHMS = ("recovery-rl", "sac-lag")


def _check_algorithm(cfg: AgentConfig) -> None:
    """The learner choice and the sac-lag fields (constraints, limit, PID gains)."""
    set_ = object.__setattr__
    if cfg.algorithm not in ALGORITHMS:
        raise _fail("algorithm", cfg.algorithm, f"one of {list(ALGORITHMS)}")
    names = cfg.constraints
    if isinstance(names, str | bytes) or not isinstance(names, Sequence):
        raise _fail("constraints", names, "a sequence of constraint names")
    names = tuple(names)
    set_(cfg, "constraints", names)
    if cfg.algorithm == "recovery-rl":
        if names:
            raise _fail("constraints", names, "() for recovery-rl (sac-lag's cost critics)")
    else:
        ok = (
            len(names) > 0
            and all(isinstance(n, str) and n.isidentifier() for n in names)
            and len(set(names)) == len(names)
        )
        if not ok:
            raise _fail("constraints", names, "distinct identifiers, at least one, for sac-lag")
        set_(cfg, "use_recovery", False)  # sac-lag has no recovery policy to switch to
    for name in ("cost_limit", "lagrange_kp", "lagrange_ki", "lagrange_kd"):
        _check_range(cfg, name, 0.0, math.inf, "a finite number >= 0", lo_closed=True)
    _check_int(cfg, "lagrange_window", minimum=1)


def _fail(name: str, value: object, expected: str) -> ValueError:
    return ValueError(f"AgentConfig.{name}={value!r} is invalid; expected {expected}")


def _check_int(cfg: AgentConfig, name: str, *, minimum: int) -> None:
    value = getattr(cfg, name)
    # bool is an int subclass; True as a size is almost certainly a mistake.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise _fail(name, value, f"an integer >= {minimum}")
    object.__setattr__(cfg, name, int(value))  # NumPy integers would not survive json.dumps


def _check_bool(cfg: AgentConfig, name: str) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, bool):
        raise _fail(name, value, "True or False")


def _check_range(
    cfg: AgentConfig,
    name: str,
    lo: float,
    hi: float,
    expected: str,
    *,
    lo_closed: bool = False,
    hi_closed: bool = False,
) -> None:
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise _fail(name, value, expected)
    above = value >= lo if lo_closed else value > lo
    below = value <= hi if hi_closed else value < hi
    if not (above and below):
        raise _fail(name, value, expected)
    object.__setattr__(cfg, name, float(value))


def _check_indices(cfg: AgentConfig, name: str, value: Sequence[int]) -> tuple[int, ...]:
    expected = f"a non-empty sequence of distinct integers in [0, {cfg.obs_dim}) (obs_dim)"
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | range):
        raise _fail(name, value, expected)
    idx = tuple(value)
    ok = (
        len(idx) > 0
        and all(isinstance(i, numbers.Integral) and not isinstance(i, bool) for i in idx)
        and all(0 <= i < cfg.obs_dim for i in idx)
        and len(set(idx)) == len(idx)
    )
    if not ok:
        raise _fail(name, idx, expected)
    return tuple(int(i) for i in idx)


def _check_vector(
    cfg: AgentConfig, name: str, value: Sequence[float], *, positive: bool
) -> tuple[float, ...]:
    kind = "positive finite" if positive else "finite"
    expected = f"{cfg.obs_dim} (obs_dim) {kind} numbers"
    if isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise _fail(name, value, expected)
    vec = tuple(value)
    ok = len(vec) == cfg.obs_dim and all(
        isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) for v in vec
    )
    if ok and positive:
        ok = all(v > 0 for v in vec)
    if not ok:
        raise _fail(name, vec, expected)
    return tuple(float(v) for v in vec)

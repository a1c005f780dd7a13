"""`TrainConfig`: every setting of one training run, in one frozen dataclass.

Each field's docstring (the string literal below it) is its one-line documentation; the
command line (`training.options`) turns it into the ``--help`` text, so a new training option
is one field here and nothing else. ``metadata["role"]`` says what a field is:

* ``"run"``: which run it is (config, seed, actors, env steps, directories); a sweep sets
  these per trial;
* ``"train"``: shapes what is learned; a sweep passes it to every trial and a finished
  trial is only reused when these match;
* ``"output"``: what is recorded or how often (evaluation, checkpoints, recordings); passed
  through by a sweep, never compared.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

from maze.env import RiskState, Setpoint
from maze.reward import Reward

RUN = {"role": "run"}
TRAIN = {"role": "train"}
OUTPUT = {"role": "output"}

#: The learners a run can train. Named here, not in `learner`: the learner layer knows an
#: algorithm and whether the recovery policy acts (`learner.AgentConfig`), and importing any
#: of it loads torch, which the command line's parser does without.
LearnerName = Literal["recovery-rl", "sac-lag", "sac"]
LEARNERS: tuple[LearnerName, ...] = get_args(LearnerName)
#: The default energy cost of a budgeted config times its budget [reward units]: spending the
#: whole budget costs as much as 0.5 m of distance in the progress reward (400 per metre), a
#: little less than the path from start to exit (docs/results/recovery_rl/README.md, round 4).
ENERGY_COST_PER_BUDGET = 200.0


@dataclass(frozen=True)
class TrainConfig:
    """One distributed Recovery RL training run on the maze (`training.train`)."""

    config: str = field(default="agnostic", metadata=RUN)
    """experiment: agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive ad<B>, ad<B>-ef<F> (no
    offline pre-training for these: --pretrain-data none)"""
    seed: int = field(default=0, metadata=RUN)
    """seed of agent and rollout actors"""
    actors: int = field(default=1, metadata=RUN)
    """rollout actors (one CPU each)"""
    env_steps: int = field(default=15_000, metadata=RUN)
    """total environment steps, over all actors"""
    out: str | None = field(default=None, metadata=RUN)
    """run directory (default: runs/<config>-s<seed>, or the resumed run's directory)"""
    resume: str | None = field(default=None, metadata={**RUN, "metavar": "DIR"})
    """continue the run in DIR (its checkpoint, buffers, counters and actor streams)"""
    progress: bool = field(default=True, metadata=RUN)
    """a progress bar on stderr"""
    ray: bool = field(default=True, metadata=RUN)
    """rollout actors and learner on Ray (without: all in this process, one call at a time)"""

    updates_per_step: float = field(default=1.0, metadata=TRAIN)
    """learner updates per env step after the warmup"""
    warmup: int = field(default=500, metadata=TRAIN)
    """env steps collected before the first update"""
    fragment: int = field(default=50, metadata=TRAIN)
    """env steps per collect request to a rollout actor"""
    tank_mode: Literal["off", "monitor", "filter"] = field(default="monitor", metadata=TRAIN)
    """tank mode of the training env"""
    max_steps: int = field(default=200, metadata=TRAIN)
    """episode time limit in env steps"""
    reward: Reward = field(default="progress", metadata=TRAIN)
    """progress: 400 per metre gained; distance: the paper's -400 per metre still to go"""
    random_warmup: int = field(default=1000, metadata=TRAIN)
    """first env steps (over all actors) taken with uniform random actions"""
    risk_state: RiskState = field(default="wrench+position", metadata=TRAIN)
    """what safety critic and recovery policy see (wrench: the paper's; blind to impacts)"""
    eps_risk: float = field(default=0.65, metadata=TRAIN)
    """risk above which the recovery policy acts"""
    violation_fraction: float = field(default=0.3, metadata=TRAIN)
    """share of violations in each safety-critic batch (0: sample the risk replay uniformly)"""
    gamma: float = field(default=0.9, metadata=TRAIN)
    """discount of the task critics (the paper's 0.9: a horizon of about 10 env steps)"""
    gamma_safe: float = field(default=0.85, metadata=TRAIN)
    """discount of the safety critic: its horizon, about 1 / (1 - gamma_safe) env steps"""
    setpoint: Setpoint = field(default="measured", metadata=TRAIN)
    """setpoint per action: measured tip + dp, or previous setpoint + dp (bounded by windup)"""
    windup: float = field(default=0.06, metadata=TRAIN)
    """integrated setpoint: largest distance of the setpoint from the measured tip [m]"""
    no_warmup_switch: bool = field(default=False, metadata=TRAIN)
    """execute the random warm-up actions unchecked (default: through the safety switch)"""
    recovery_sample: bool = field(default=False, metadata=TRAIN)
    """sample the recovery policy in training instead of taking its mode (the reference's)"""
    recovery_penalty: float = field(default=0.0, metadata=TRAIN)
    """reward added to the task policy's record of a step the recovery policy took over"""
    task_record: Literal["proposed", "executed"] = field(default="proposed", metadata=TRAIN)
    """action in the task record of an overridden step: the proposal (Recovery RL's) or the
    recovery's"""
    switch_explore: float = field(default=0.0, metadata=TRAIN)
    """share of flagged proposals executed anyway in training (after the warm-up)"""
    energy_cost: float | None = field(default=None, metadata=TRAIN)
    """reward subtracted per joule the tank gives (0: the paper's reward); unset: 200 / budget
    where the budget is enforced (eb4: 50, eb8: 25), else 0"""
    budget_margin: float = field(default=0.1, metadata=TRAIN)
    """share of an enforced budget the training episodes may not use (0: the config's budget;
    evaluations and model tests keep the config's)"""
    risk_cost: Literal["enforced", "force"] = field(default="force", metadata=TRAIN)
    """the violations the safety critic learns as its cost: every enforced one (the paper's) or
    force violations only (budget and flow violations still end the episode)"""
    learner: LearnerName = field(
        default="recovery-rl", metadata={**TRAIN, "alias": ("--no-recovery", "sac")}
    )
    """recovery-rl; sac-lag (SAC-Lagrangian, a PID multiplier per enforced constraint); sac"""
    cost_limit: float = field(default=0.0, metadata=TRAIN)
    """sac-lag: allowed mean episode cost of each enforced constraint (0: no violations)"""
    lagrange_kp: float = field(default=1.0, metadata=TRAIN)
    """sac-lag: proportional gain of the PID rule that sets the Lagrange multipliers"""
    lagrange_ki: float = field(default=0.1, metadata=TRAIN)
    """sac-lag: integral gain of the PID rule (integral of J_c - cost_limit, kept >= 0)"""
    lagrange_kd: float = field(default=0.0, metadata=TRAIN)
    """sac-lag: derivative gain of the PID rule (on rises of the episode cost only)"""
    lagrange_window: int = field(default=10, metadata=TRAIN)
    """sac-lag: finished training episodes per PID step (their mean cost is J_c)"""
    pretrain_updates: int = field(default=3_000, metadata=TRAIN)
    """risk-only updates of the offline pre-training"""
    pretrain_transitions: int = field(default=40_000, metadata=TRAIN)
    """offline transitions to collect for pretrain_data auto"""
    pretrain_data: str | None = field(default=None, metadata={**TRAIN, "metavar": "DIR"})
    """offline data: DIR, auto (collect to OUT/offline), none; unset: auto for recovery-rl"""
    offline_replay: Literal["auto", "none", "risk", "task", "both"] = field(
        default="auto", metadata=TRAIN
    )
    """after pre-training the offline data stay in the risk replay (the reference's), seed the
    task replay (reward recomputed in the run's form), both, or neither; auto: both when the
    run pre-trains on offline data"""

    learner_threads: int = field(default=0, metadata=OUTPUT)
    """torch threads of the learner (0: for one seed the CPUs the rollout actors leave, for a
    group of seeds every CPU of the run; at most 4)"""
    eval_every: int = field(default=5000, metadata=OUTPUT)
    """evaluate every N updates and at the end (0: never)"""
    eval_episodes: int = field(default=10, metadata=OUTPUT)
    """episodes per evaluation"""
    checkpoint_every: int = field(default=0, metadata=OUTPUT)
    """also checkpoint every N updates (0: only at the end)"""
    rerun: str | None = field(default=None, metadata={**OUTPUT, "metavar": "SINK"})
    """Rerun sink: save:PATH, spawn[:PORT], serve[:PORT] or none (default: save:OUT/training.rrd)"""
    trace_every: int = field(default=50, metadata=OUTPUT)
    """record the tick-level tank energy of every N-th episode of each actor (0: none)"""

    # -- checks ---------------------------------------------------------------------------

    def validate(self) -> TrainConfig:
        """Check every value (no files read); returns self. Raises ValueError naming the
        value and what is allowed."""
        from maze.config import ExperimentConfig

        ExperimentConfig.parse(self.config)  # the env's own message for unknown names
        for name, allowed in _choices().items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"--{_flag(name)}={getattr(self, name)!r} is not one of {list(allowed)}"
                )
        at_least = {
            "actors": 1,
            "env_steps": 1,
            "warmup": 0,
            "fragment": 1,
            "eval_every": 0,
            "eval_episodes": 1,
            "checkpoint_every": 0,
            "max_steps": 1,
            "seed": 0,
            "random_warmup": 0,
            "pretrain_updates": 1,
            "trace_every": 0,
            "pretrain_transitions": 1,
            "learner_threads": 0,
            "lagrange_window": 1,
        }
        for name, low in at_least.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"--{_flag(name)}={value!r} must be an integer >= {low}")
            if value < low:
                raise ValueError(f"--{_flag(name)}={value} must be >= {low}")
        ups = self.updates_per_step
        if not (isinstance(ups, (int, float)) and math.isfinite(ups) and ups > 0):
            raise ValueError(f"--updates-per-step={ups} must be a finite number > 0")
        pen = self.recovery_penalty
        if isinstance(pen, bool) or not (isinstance(pen, (int, float)) and math.isfinite(pen)):
            raise ValueError(f"--recovery-penalty={pen} must be a finite number")
        w = self.windup
        if isinstance(w, bool) or not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
            raise ValueError(f"--windup={w} must be a finite distance > 0 [m]")
        if not 0 < self.eps_risk < 1:
            raise ValueError(f"--eps-risk={self.eps_risk} must be in (0, 1)")
        if not 0 <= self.violation_fraction < 1:
            raise ValueError(f"--violation-fraction={self.violation_fraction} must be in [0, 1)")
        if not 0 <= self.switch_explore <= 1:
            raise ValueError(f"--switch-explore={self.switch_explore} must be in [0, 1]")
        ec = self.energy_cost
        if ec is not None and (
            isinstance(ec, bool)
            or not (isinstance(ec, (int, float)) and math.isfinite(ec) and ec >= 0)
        ):
            raise ValueError(f"--energy-cost={ec} must be a finite reward per joule >= 0")
        bm = self.budget_margin
        if isinstance(bm, bool) or not (isinstance(bm, (int, float)) and 0 <= bm < 1):
            raise ValueError(f"--budget-margin={bm} must be a share of the budget in [0, 1)")
        if not 0 < self.gamma < 1:
            raise ValueError(f"--gamma={self.gamma} must be in (0, 1)")
        if not 0 <= self.gamma_safe < 1:
            raise ValueError(f"--gamma-safe={self.gamma_safe} must be in [0, 1)")
        for name in ("cost_limit", "lagrange_kp", "lagrange_ki", "lagrange_kd"):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and v >= 0):
                raise ValueError(f"--{_flag(name)}={v!r} must be a finite number >= 0")
        if self.pretrain_data not in (None, "none"):
            if self.resume is not None:
                raise ValueError(
                    "--pretrain-data cannot be combined with --resume (the resumed "
                    "agent was already trained)"
                )
            if self.learner == "sac":
                raise ValueError(
                    "--pretrain-data with --learner sac: plain SAC never uses the safety "
                    "critic the pre-training trains"
                )
            if self.learner == "sac-lag":
                raise ValueError(
                    "--pretrain-data with --learner sac-lag: SAC-Lagrangian has no safety "
                    "critic or recovery policy to pre-train"
                )
        if (
            self.offline_replay not in ("auto", "none")
            and self.pretrain_source == "none"
            and not self.resume
        ):
            # A resumed run has its offline records in the replays of its checkpoint.
            raise ValueError(
                f"--offline-replay={self.offline_replay}: this run reads no offline data "
                "(it needs Recovery RL with --pretrain-data DIR or auto)"
            )
        if not self.ray and self.actors != 1:
            raise ValueError(f"--actors={self.actors}: without Ray (--no-ray) there is one actor")
        return self

    @property
    def pretrain_source(self) -> str:
        """The offline data actually used: a directory, "auto" or "none" (defaults resolved:
        Recovery RL pre-trains on collected data; plain SAC, SAC-Lagrangian and a resumed run
        do not)."""
        if self.pretrain_data is not None:
            return self.pretrain_data
        if self.learner != "recovery-rl" or self.resume is not None:
            return "none"
        return "auto"

    @property
    def offline_kept(self) -> str:
        """What of the offline data stays in the online replays: `offline_replay`, with auto
        resolved (both when the run pre-trains on offline data, else none)."""
        if self.offline_replay != "auto":
            return self.offline_replay
        return "both" if self.pretrain_source != "none" else "none"

    @property
    def effective_energy_cost(self) -> float:
        """The energy cost per joule this config trains with: `energy_cost`, or unset
        ``ENERGY_COST_PER_BUDGET / budget`` where the config enforces its budget, else 0."""
        if self.energy_cost is not None:
            return float(self.energy_cost)
        from maze.config import ExperimentConfig

        exp = ExperimentConfig.parse(self.config)
        if "tank" not in exp.enforce:
            return 0.0
        return ENERGY_COST_PER_BUDGET / (exp.tank.e_up - exp.tank.e_low)

    # -- views ----------------------------------------------------------------------------

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def fields_with_role(cls, *roles: str) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if f.metadata.get("role") in roles]

    def trial_params(self) -> dict[str, Any]:
        """What a finished sweep trial must match to be reused: env steps and every field
        that shapes learning."""
        return {
            "env_steps": self.env_steps,
            **{
                f.name: getattr(self, f.name)
                for f in self.fields_with_role("train")
                if f.name != "pretrain_data"  # where the data lies, not how it learns
            },
        }


def learner_name(params: Mapping[str, Any]) -> LearnerName:
    """The learner that `params` name, for every record that names one: a run's or trial's
    parameters, a table row (``learner``), or an agent config (``algorithm``,
    ``use_recovery``); none of them: Recovery RL, the default.

    Parameters recorded before ``--learner`` (trial markers, scripts' changes) marked plain
    SAC ``no_recovery: true``, next to the default learner; they still read as "sac". A name
    outside `LEARNERS` (a hand-made record) comes back as it is, for the caller to show.
    """
    if params.get("no_recovery"):
        return "sac"
    if params.get("learner"):
        return cast(LearnerName, str(params["learner"]))
    if params.get("algorithm") == "sac-lag":
        return "sac-lag"
    return "sac" if params.get("use_recovery") is False else "recovery-rl"


@functools.cache
def _choices() -> dict[str, tuple[Any, ...]]:
    """The allowed values of every `TrainConfig` field typed by a Literal."""
    hints = typing.get_type_hints(TrainConfig)
    return {
        f.name: get_args(hints[f.name])
        for f in dataclasses.fields(TrainConfig)
        if typing.get_origin(hints[f.name]) is Literal
    }


def _flag(name: str) -> str:
    return name.replace("_", "-")

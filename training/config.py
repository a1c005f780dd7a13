"""`TrainConfig`: every setting of one training run, in one frozen dataclass.

Each field's docstring (the string literal below it) is its one-line documentation; the
command line (`training.options`) turns it into the ``--help`` text, so a new training option
is one field here and nothing else. Its metadata says where it belongs:

* ``metadata["section"]``: what it is about, one of `SECTIONS` (run and output, environment
  and tank, learner, Recovery RL, SAC-Lagrangian, pre-training and offline data, evaluation).
  The fields are ordered by section; ``cfg.section("sac_lag")`` reads one as a dict, and
  ``passive-rl train --help`` shows one argument group per section. The config stays flat
  (every caller reads ``cfg.field``), as RLlib's ``AlgorithmConfig`` is flat attributes
  grouped by section.
* ``metadata["role"]``: what a sweep does with it:

  * ``"run"``: which run it is (config, seed, actors, env steps, directories); a sweep sets
    these per trial;
  * ``"train"``: shapes what is learned; a sweep passes it to every trial and a finished
    trial is only reused when these match;
  * ``"output"``: what is recorded or how often (evaluation, checkpoints, recordings); passed
    through by a sweep, never compared.

* what `TrainConfig.validate` allows: the values of a ``Literal`` type, ``at_least`` for an
  integer, `Bounds` for a number.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

from learner.precision import Precision
from maze.env import RiskState, Setpoint
from maze.reward import Reward
from maze.tasks import TaskName

#: What a sweep does with a field (see the module docstring).
Role = Literal["run", "train", "output"]
#: The sections of a `TrainConfig`, in the order of its fields.
SectionName = Literal["run", "env", "learner", "recovery", "sac_lag", "pretrain", "eval"]
#: Each section's title (its argument group in ``--help``), in order.
SECTIONS: dict[SectionName, str] = {
    "run": "run and output",
    "env": "environment and tank",
    "learner": "learner",
    "recovery": "Recovery RL",
    "sac_lag": "SAC-Lagrangian",
    "pretrain": "pre-training and offline data",
    "eval": "evaluation",
}

#: The learners a run can train. Named here, not in `learner`: the learner layer knows an
#: algorithm and whether the recovery policy acts (`learner.AgentConfig`), and importing any
#: of it loads torch, which the command line's parser does without.
LearnerName = Literal["recovery-rl", "sac-lag", "sac"]
LEARNERS: tuple[LearnerName, ...] = get_args(LearnerName)
#: The default energy cost of a budgeted config times its budget [reward units]: spending the
#: whole budget costs as much as 0.5 m of distance in the progress reward (400 per metre), a
#: little less than the path from start to exit (docs/results/recovery_rl/README.md, round 4).
#: The flow cost of a config that enforces a flow limit, unless given (docs/results/breadth:
#: eb8-ef7 reached the exit in 100 of 100 model-test episodes in 5 of 5 seeds with it, and in
#: 1, 57, 97, 0 and 29 without).
FLOW_COST_DEFAULT = 10.0
ENERGY_COST_PER_BUDGET = 200.0


@dataclass(frozen=True)
class Bounds:
    """The numbers a field allows: finite, from `low` to `high`, each end open or closed as
    `ends` says (``"[)"``: low included, high not); `what` words it for the error (default:
    the interval, e.g. ``in [0, 1)``)."""

    low: float = -math.inf
    high: float = math.inf
    ends: str = "[]"
    what: str = ""

    def __post_init__(self) -> None:
        if self.ends not in ("[]", "[)", "(]", "()"):
            raise ValueError(f"Bounds.ends={self.ends!r} is not one of '[]', '[)', '(]', '()'")

    def admits(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        v = float(value)
        if not math.isfinite(v):
            return False
        above = v >= self.low if self.ends[0] == "[" else v > self.low
        below = v <= self.high if self.ends[1] == "]" else v < self.high
        return above and below

    def describe(self) -> str:
        return self.what or f"in {self.ends[0]}{self.low}, {self.high}{self.ends[1]}"


def _meta(section: SectionName, role: Role, **more: Any) -> dict[str, Any]:
    """A field's metadata: its section and role, and what else the command line or the checks
    read (``at_least``, ``bounds``, ``metavar``, ``alias``)."""
    return {"section": section, "role": role, **more}


#: The checks of several fields.
_PROBABILITY_OPEN = Bounds(0, 1, "()")
_SHARE = Bounds(0, 1, "[)")
_GAIN = Bounds(0, math.inf, "[)", "a finite number >= 0")


@dataclass(frozen=True)
class TrainConfig:
    """One distributed Recovery RL training run on the maze (`training.train`)."""

    # -- run and output -------------------------------------------------------------------
    seed: int = field(default=0, metadata=_meta("run", "run", at_least=0))
    """seed of agent and rollout actors"""
    actors: int = field(default=1, metadata=_meta("run", "run", at_least=1))
    """rollout actors (one CPU each)"""
    env_steps: int = field(default=15_000, metadata=_meta("run", "run", at_least=1))
    """total environment steps, over all actors"""
    out: str | None = field(default=None, metadata=_meta("run", "run"))
    """run directory (default: runs/<config>-s<seed>, or the resumed run's directory)"""
    resume: str | None = field(default=None, metadata=_meta("run", "run", metavar="DIR"))
    """continue the run in DIR (its checkpoint, buffers, counters and actor streams)"""
    progress: bool = field(default=True, metadata=_meta("run", "run"))
    """a progress bar on stderr"""
    ray: bool = field(default=True, metadata=_meta("run", "run"))
    """rollout actors and learner on Ray (without: all in this process, one call at a time)"""
    checkpoint_every: int = field(default=2000, metadata=_meta("run", "output", at_least=0))
    """also checkpoint every N updates (0: only at the end); a run whose learner dies goes on
    from the last one"""
    log_every: int = field(default=250, metadata=_meta("run", "output", at_least=0))
    """a train row in metrics.jsonl every N updates: the learner's mean losses, entropy
    coefficient, risk and Lagrange multipliers since the last one (0: none)"""
    tensorboard: bool = field(default=True, metadata=_meta("run", "output"))
    """the metrics as TensorBoard event files in OUT/tensorboard (tensorboard --logdir runs)"""
    rerun: str | None = field(default=None, metadata=_meta("run", "output", metavar="SINK"))
    """Rerun sink: save:PATH, spawn[:PORT], serve[:PORT] or none (default: save:OUT/training.rrd)"""
    trace_every: int = field(default=50, metadata=_meta("run", "output", at_least=0))
    """record the tick-level tank energy of every N-th episode of each actor (0: none)"""

    # -- environment and tank -------------------------------------------------------------
    config: str = field(default="agnostic", metadata=_meta("env", "run"))
    """experiment: agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive ad<B>, ad<B>-ef<F> (no
    offline pre-training for these: --pretrain-data none)"""
    task: TaskName = field(default="maze", metadata=_meta("env", "train"))
    """the task: maze (PassiveMaze-v0) or peg-in-hole (PassivePegInHole-v0; its offline data
    come from its own behaviour policy)"""
    tank_mode: Literal["off", "monitor", "filter"] = field(
        default="monitor", metadata=_meta("env", "train")
    )
    """tank mode of the training env"""
    max_steps: int = field(default=200, metadata=_meta("env", "train", at_least=1))
    """episode time limit in env steps"""
    reward: Reward = field(default="progress", metadata=_meta("env", "train"))
    """progress: 400 per metre gained; distance: the paper's -400 per metre still to go"""
    setpoint: Setpoint = field(default="measured", metadata=_meta("env", "train"))
    """setpoint per action: measured tip + dp, or previous setpoint + dp (bounded by windup)"""
    windup: float = field(
        default=0.06,
        metadata=_meta(
            "env", "train", bounds=Bounds(0, math.inf, "(]", "a finite distance > 0 [m]")
        ),
    )
    """integrated setpoint: largest distance of the setpoint from the measured tip [m]"""
    energy_cost: float | None = field(
        default=None,
        metadata=_meta(
            "env", "train", bounds=Bounds(0, math.inf, "[)", "a finite reward per joule >= 0")
        ),
    )
    """reward subtracted per joule the tank gives (0: the paper's reward); unset: 200 / budget
    where the budget is enforced (eb4: 50, eb8: 25), else 0"""
    flow_cost: float | None = field(
        default=None,
        metadata=_meta("env", "train", bounds=Bounds(0, math.inf, "[)", "a finite reward >= 0")),
    )
    """reward subtracted per step at the flow limit where one is enforced, from 0 at half of
    it, linearly, so that the policy sees the power it commands (0: the paper's reward);
    unset: 10 where the flow limit is enforced (eb8-ef7 learns with it in 5 of 5 seeds, 2 of
    5 without), else 0"""
    budget_margin: float = field(
        default=0.1,
        metadata=_meta(
            "env", "train", bounds=Bounds(0, 1, "[)", "a share of the budget in [0, 1)")
        ),
    )
    """share of an enforced budget the training episodes may not use (0: the config's budget;
    evaluations and model tests keep the config's)"""

    # -- learner --------------------------------------------------------------------------
    learner: LearnerName = field(
        default="recovery-rl", metadata=_meta("learner", "train", alias=("--no-recovery", "sac"))
    )
    """recovery-rl; sac-lag (SAC-Lagrangian, a PID multiplier per enforced constraint); sac"""
    updates_per_step: float = field(
        default=1.0,
        metadata=_meta("learner", "train", bounds=Bounds(0, math.inf, "(]", "a finite number > 0")),
    )
    """learner updates per env step after the warmup"""
    warmup: int = field(default=500, metadata=_meta("learner", "train", at_least=0))
    """env steps collected before the first update"""
    fragment: int = field(default=50, metadata=_meta("learner", "train", at_least=1))
    """env steps per collect request to a rollout actor"""
    random_warmup: int = field(default=1000, metadata=_meta("learner", "train", at_least=0))
    """first env steps (over all actors) taken with uniform random actions"""
    gamma: float = field(default=0.9, metadata=_meta("learner", "train", bounds=_PROBABILITY_OPEN))
    """discount of the task critics (the paper's 0.9: a horizon of about 10 env steps)"""
    learner_threads: int = field(default=0, metadata=_meta("learner", "output", at_least=0))
    """torch threads of the learner (0: every CPU of the run, at most 4: the rollout actors
    mostly wait on it)"""
    precision: Precision = field(default="fp32", metadata=_meta("learner", "train"))
    """the update's hidden-layer products: fp32, bf16 (fp32 accumulation, master weights and
    optimiser state; about 2x faster on CPUs with bf16 units) or auto (bf16 where the
    learner's device runs it faster); a resumed run keeps its own (fp32 by default until
    docs/results/precision shows bf16 learning unchanged)"""

    # -- Recovery RL ----------------------------------------------------------------------
    risk_state: RiskState = field(default="wrench+position", metadata=_meta("recovery", "train"))
    """what safety critic and recovery policy see (wrench: the paper's; blind to impacts)"""
    eps_risk: float = field(
        default=0.65, metadata=_meta("recovery", "train", bounds=_PROBABILITY_OPEN)
    )
    """risk above which the recovery policy acts"""
    violation_fraction: float = field(
        default=0.3, metadata=_meta("recovery", "train", bounds=_SHARE)
    )
    """share of violations in each safety-critic batch (0: sample the risk replay uniformly)"""
    gamma_safe: float = field(default=0.85, metadata=_meta("recovery", "train", bounds=_SHARE))
    """discount of the safety critic: its horizon, about 1 / (1 - gamma_safe) env steps"""
    risk_cost: Literal["enforced", "force"] = field(
        default="force", metadata=_meta("recovery", "train")
    )
    """the violations the safety critic learns as its cost: every enforced one (the paper's) or
    force violations only (budget and flow violations still end the episode)"""
    no_warmup_switch: bool = field(default=False, metadata=_meta("recovery", "train"))
    """execute the random warm-up actions unchecked (default: through the safety switch)"""
    recovery_sample: bool = field(default=False, metadata=_meta("recovery", "train"))
    """sample the recovery policy in training instead of taking its mode (the reference's)"""
    recovery_penalty: float = field(
        default=0.0, metadata=_meta("recovery", "train", bounds=Bounds(what="a finite number"))
    )
    """reward added to the task policy's record of a step the recovery policy took over"""
    task_record: Literal["proposed", "executed"] = field(
        default="proposed", metadata=_meta("recovery", "train")
    )
    """action in the task record of an overridden step: the proposal (Recovery RL's) or the
    recovery's"""
    switch_explore: float = field(
        default=0.0, metadata=_meta("recovery", "train", bounds=Bounds(0, 1, "[]"))
    )
    """share of flagged proposals executed anyway in training (after the warm-up)"""

    # -- SAC-Lagrangian -------------------------------------------------------------------
    cost_limit: float = field(default=0.0, metadata=_meta("sac_lag", "train", bounds=_GAIN))
    """sac-lag: allowed mean episode cost of each enforced constraint (0: no violations)"""
    lagrange_kp: float = field(default=1.0, metadata=_meta("sac_lag", "train", bounds=_GAIN))
    """sac-lag: proportional gain of the PID rule that sets the Lagrange multipliers"""
    lagrange_ki: float = field(default=0.1, metadata=_meta("sac_lag", "train", bounds=_GAIN))
    """sac-lag: integral gain of the PID rule (integral of J_c - cost_limit, kept >= 0)"""
    lagrange_kd: float = field(default=0.0, metadata=_meta("sac_lag", "train", bounds=_GAIN))
    """sac-lag: derivative gain of the PID rule (on rises of the episode cost only)"""
    lagrange_window: int = field(default=10, metadata=_meta("sac_lag", "train", at_least=1))
    """sac-lag: finished training episodes per PID step (their mean cost is J_c)"""

    # -- pre-training and offline data ----------------------------------------------------
    pretrain_updates: int = field(default=3_000, metadata=_meta("pretrain", "train", at_least=1))
    """risk-only updates of the offline pre-training"""
    pretrain_transitions: int = field(
        default=40_000, metadata=_meta("pretrain", "train", at_least=1)
    )
    """offline transitions to collect for pretrain_data auto"""
    pretrain_data: str | None = field(
        default=None, metadata=_meta("pretrain", "train", metavar="DIR")
    )
    """offline data: DIR, auto (collect to OUT/offline), none; unset: auto for recovery-rl
    (plain SAC: the data only seed its task replay; SAC-Lagrangian: its task and cost replays;
    neither pre-trains)"""
    offline_replay: Literal["auto", "none", "risk", "task", "both"] = field(
        default="auto", metadata=_meta("pretrain", "train")
    )
    """after pre-training the offline data stay in the risk replay (the reference's;
    SAC-Lagrangian: its cost replay), seed the task replay (reward recomputed in the run's
    form), both, or neither; auto: both when the run reads offline data (plain SAC: task)"""

    # -- evaluation -----------------------------------------------------------------------
    eval_every: int = field(default=5000, metadata=_meta("eval", "output", at_least=0))
    """evaluate every N updates and at the end (0: never)"""
    eval_episodes: int = field(default=10, metadata=_meta("eval", "output", at_least=1))
    """episodes per evaluation"""

    # -- checks ---------------------------------------------------------------------------

    def validate(self) -> TrainConfig:
        """Check every value (no files read); returns self. Raises ValueError naming the
        value and what is allowed."""
        from maze.config import ExperimentConfig

        ExperimentConfig.parse(self.config)  # the env's own message for unknown names
        self._check_values()
        self._check_pretraining()
        if not self.ray and self.actors != 1:
            raise ValueError(f"--actors={self.actors}: without Ray (--no-ray) there is one actor")
        return self

    def _check_values(self) -> None:
        """Each field on its own: a Literal's values, an integer's ``at_least``, a number's
        `Bounds` (an optional field may also be None)."""
        choices = _choices()
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in choices and value not in choices[f.name]:
                raise ValueError(
                    f"--{_flag(f.name)}={value!r} is not one of {list(choices[f.name])}"
                )
            if "at_least" in f.metadata:
                low = f.metadata["at_least"]
                if not isinstance(value, int) or isinstance(value, bool):
                    raise ValueError(f"--{_flag(f.name)}={value!r} must be an integer >= {low}")
                if value < low:
                    raise ValueError(f"--{_flag(f.name)}={value} must be >= {low}")
            bounds: Bounds | None = f.metadata.get("bounds")
            unset = value is None and f.default is None  # an optional number left unset
            if bounds is not None and not unset and not bounds.admits(value):
                raise ValueError(f"--{_flag(f.name)}={value!r} must be {bounds.describe()}")

    def _check_pretraining(self) -> None:
        """The offline data and the learner, the resume and the offline replay together."""
        if self.task != "maze" and self.setpoint != "measured":
            raise ValueError(
                f"--setpoint={self.setpoint} with --task {self.task}: that task has the "
                "measured setpoint only"
            )
        if self.pretrain_data not in (None, "none"):
            if self.resume is not None:
                raise ValueError(
                    "--pretrain-data cannot be combined with --resume (the resumed "
                    "agent was already trained)"
                )
            if not self.pretrains and self.offline_replay == "none":
                raise ValueError(
                    f"--offline-replay=none with --learner {self.learner}: it pre-trains "
                    "nothing, so its offline data would go unused; leave --pretrain-data out"
                )
            if self.learner == "sac" and self.offline_replay not in ("auto", "task"):
                raise ValueError(
                    f"--offline-replay={self.offline_replay} with --learner sac: plain SAC "
                    "has no risk replay; its offline data seed the task replay (auto or task)"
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

    @property
    def pretrains(self) -> bool:
        """Whether offline data pre-train the learner (Recovery RL's safety critic and recovery
        policy); plain SAC and SAC-Lagrangian only keep them in their replays."""
        return self.learner == "recovery-rl"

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
        if self.pretrain_source == "none":
            return "none"
        # Plain SAC has no risk replay and nothing to pre-train: the data seed its task replay.
        # SAC-Lagrangian's cost replay takes them as its costs (one column per constraint).
        return "task" if self.learner == "sac" else "both"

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

    @property
    def effective_flow_cost(self) -> float:
        """The flow cost this config trains with: 0 where it enforces no flow limit (the term
        has nothing to measure against), else `flow_cost`, unset ``FLOW_COST_DEFAULT``."""
        from maze.config import ExperimentConfig

        if "flow" not in ExperimentConfig.parse(self.config).enforce:
            return 0.0
        return FLOW_COST_DEFAULT if self.flow_cost is None else float(self.flow_cost)

    # -- views ----------------------------------------------------------------------------

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def fields_with_role(cls, *roles: str) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if f.metadata.get("role") in roles]

    @classmethod
    def fields_in(cls, section: str) -> list[dataclasses.Field]:
        """The fields of one section (a name of `SECTIONS`), in order; ValueError for
        another name."""
        if section not in SECTIONS:
            raise ValueError(f"TrainConfig section {section!r} is not one of {list(SECTIONS)}")
        return [f for f in dataclasses.fields(cls) if f.metadata["section"] == section]

    @staticmethod
    def sections() -> list[tuple[SectionName, str]]:
        """(name, title) of every section, in the order of the fields."""
        return list(SECTIONS.items())

    def section(self, name: str) -> dict[str, Any]:
        """The values of one section (``cfg.section("sac_lag")``), field name -> value, in
        order; ValueError for a name not in `SECTIONS`."""
        return {f.name: getattr(self, f.name) for f in self.fields_in(name)}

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

"""`SweepConfig`, the options of one sweep, and the parsers of its list options (configs,
seeds, learners); `training.sweeps` runs it."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

from training.config import LEARNERS, LearnerName, TrainConfig

DEFAULT_CONFIGS = "agnostic,eb4,eb8,eb10,eb8-ef7"


@dataclass(frozen=True)
class SweepConfig:
    """Every (config, seed) trial of one training setup, or every (learner, config, seed) of
    several learners (`sweep`)."""

    configs: str = DEFAULT_CONFIGS
    """comma-separated experiment configs"""
    learners: str = ""
    """comma-separated learners side by side (recovery-rl, sac-lag, sac); with two or more
    each trial is in OUT/<learner>/<config>/seed<k> (default: --learner alone, in
    OUT/<config>/seed<k>)"""
    seeds: str = "0-9"
    """seeds: a range 0-9, a list 0,3,5, or both"""
    env_steps: int = 10_000
    """env steps per trial"""
    env_steps_for: str = ""
    """env steps of some configs instead, e.g. eb4=35000,eb8=25000 (the others: --env-steps)"""
    out: str = "runs/sweep"
    """sweep directory"""
    actors_per_trial: int = 1
    """rollout actors per trial"""
    max_parallel: int = 0
    """at most this many learners at once (0: as many as the CPUs allow)"""
    seeds_per_learner: int = 5
    """seeds of one config (and learner) trained together in one learner (stacked networks);
    1: alone"""
    grid: str = ""
    """a grid over training options: every trial once per combination, in
    OUT/<option=value,...>/<config>/seed<k>, e.g. eps_risk=0.5,0.65,0.8 or, over two options,
    eps_risk=0.5,0.8;cost_limit=0,5; variant=default,paper-faithful names whole settings
    (VARIANTS), in OUT/<variant>/..."""
    logger: Literal["none", "wandb", "mlflow"] = "none"
    """also send each trial's reported metrics to Weights & Biases (project passive-rl) or
    MLflow (./mlruns, or MLFLOW_TRACKING_URI), through Tune's logger callbacks; needs the
    package: pip install wandb / mlflow"""
    max_failures: int = 3
    """restarts of a trial whose node or process died, each from its last checkpoint"""
    storage: str = ""
    """where Ray Tune keeps the experiment and each trial's checkpoints: a directory, an NFS
    path or a URI Tune takes, e.g. s3://bucket/sweeps (default: OUT/tune)"""
    record: bool = False
    """record each trial's training in Rerun, to OUT/<config>/seed<k>/training.rrd (the tank
    energy of its traced episodes, e.g. for evaluate training-energy)"""
    trial: TrainConfig = field(default_factory=TrainConfig)
    """the training options every trial gets (its run fields are set per trial)"""

    def validate(self) -> tuple[list[str], list[int]]:
        """Check the values; returns the parsed configs and seeds. ValueError otherwise."""
        if self.actors_per_trial < 1:
            raise ValueError(f"--actors-per-trial={self.actors_per_trial} must be >= 1")
        if self.max_parallel < 0:
            raise ValueError(f"--max-parallel={self.max_parallel} must be >= 0")
        if self.seeds_per_learner < 1:
            raise ValueError(f"--seeds-per-learner={self.seeds_per_learner} must be >= 1")
        if self.logger not in ("none", "wandb", "mlflow"):
            raise ValueError(f"--logger={self.logger!r} must be one of none, wandb, mlflow")
        if self.logger != "none":
            import importlib.util

            if importlib.util.find_spec(self.logger) is None:
                raise ValueError(
                    f"--logger {self.logger} needs the {self.logger} package: "
                    f"pip install {self.logger}"
                )
        if self.max_failures < 0:
            raise ValueError(f"--max-failures={self.max_failures} must be >= 0")
        if self.trial.rerun not in (None, "none"):
            raise ValueError(
                f"--rerun={self.trial.rerun!r}: a sweep records with --record (each "
                "trial to OUT/<config>/seed<k>/training.rrd) and takes --rerun none only"
            )
        self.learner_list()
        self.grid_points()
        configs = parse_configs(self.configs)
        unknown = sorted(set(self.steps_per_config()) - set(configs))
        if unknown:
            raise ValueError(
                f"--env-steps-for names {unknown}, which are not among --configs {configs}"
            )
        return configs, parse_seeds(self.seeds)

    def steps_per_config(self) -> dict[str, int]:
        """`env_steps_for` parsed: {config: env steps} (ValueError naming a bad entry)."""
        out: dict[str, int] = {}
        for item in filter(None, (x.strip() for x in str(self.env_steps_for).split(","))):
            name, sep, value = item.partition("=")
            try:
                steps = int(value) if sep else 0
            except ValueError:
                steps = 0
            if not name.strip() or steps < 1:
                raise ValueError(
                    f"--env-steps-for entry {item!r} must be CONFIG=STEPS with STEPS an "
                    "integer >= 1, e.g. eb4=35000"
                )
            out[name.strip().lower()] = steps
        return out

    def steps_for(self, config: str) -> int:
        """Env steps of `config`'s trials: its `env_steps_for` entry, else `env_steps`."""
        return self.steps_per_config().get(config, self.env_steps)

    def learner_list(self) -> list[LearnerName]:
        """The learners of this sweep, in order (ValueError for an unknown name)."""
        if not str(self.learners).strip():
            return [self.trial.learner]
        names = parse_learners(self.learners)
        if self.trial.learner != "recovery-rl":
            raise ValueError(
                f"--learners {self.learners!r} sets each trial's learner; it cannot be combined "
                f"with --learner {self.trial.learner}"
            )
        return names

    @property
    def per_learner_dirs(self) -> bool:
        """Run directories OUT/<learner>/<config>/seed<k> (two or more learners), else
        OUT/<config>/seed<k>."""
        return len(self.learner_list()) > 1

    def learner_trial(self, learner: LearnerName) -> TrainConfig:
        """The training options of `learner`'s trials (run fields set per trial later): with
        `learners` given, `trial` with that learner, pre-training data for Recovery RL only."""
        if not str(self.learners).strip():
            return self.trial
        changes: dict[str, Any] = {"learner": learner}
        if learner != "recovery-rl":
            changes["pretrain_data"] = None  # nothing to pre-train
        return self.trial.replace(**changes)

    def grid_points(self) -> list[dict[str, Any]]:
        """Every combination of `grid`'s values, in its order ([{}] without a grid).
        ValueError naming a bad entry: an option that is not one of what a trial learns from
        (``TrainConfig``'s "train" fields; the learner and config have their own sweep
        options), a value its type does not take, an option named twice."""
        import itertools

        from training.options import parse_value

        allowed = {f.name for f in TrainConfig.fields_with_role("train")} - {"learner"}
        axes: dict[str, list[Any]] = {}
        for item in filter(None, (x.strip() for x in str(self.grid).split(";"))):
            name, sep, values = item.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or not values.strip():
                raise ValueError(f"--grid entry {item!r} must be OPTION=V1,V2,...")
            if name == "variant":
                axes[name] = [v.strip() for v in values.split(",")]
                unknown = [v for v in axes[name] if v not in VARIANTS]
                if unknown or len(set(axes[name])) != len(axes[name]):
                    raise ValueError(
                        f"--grid variant={values}: expected distinct names among "
                        f"{', '.join(VARIANTS)}"
                    )
                continue
            if name not in allowed:
                raise ValueError(
                    f"--grid option {name!r} is not a training option a grid can vary; "
                    f"allowed: {', '.join(sorted(allowed))}"
                )
            if name in axes:
                raise ValueError(f"--grid names {name!r} twice")
            axes[name] = [parse_value(TrainConfig, name, v) for v in values.split(",")]
            if len(set(map(repr, axes[name]))) != len(axes[name]):
                raise ValueError(f"--grid {name} repeats a value: {values!r}")
        points = [
            dict(zip(axes, combo, strict=True)) for combo in itertools.product(*axes.values())
        ]
        for point in points:
            settings = self.point_settings(point)
            clash = sorted(set(VARIANTS.get(point.get("variant", ""), {})) & set(point))
            if clash:
                raise ValueError(
                    f"--grid varies {', '.join(clash)}, which variant={point['variant']} sets"
                )
            self.trial.replace(**settings).validate()  # a value the option does not allow
        return points

    @staticmethod
    def point_settings(point: dict[str, Any]) -> dict[str, Any]:
        """The training options of a grid point, its variant's (VARIANTS) expanded."""
        settings = {k: v for k, v in point.items() if k != "variant"}
        return {**VARIANTS.get(point.get("variant", ""), {}), **settings}

    @staticmethod
    def variant(point: dict[str, Any]) -> str:
        """The name of a grid point: ``option=value,...``, led by its variant's name where it
        has one ("" without a grid; the variant "default" alone is "default")."""
        parts = [str(point["variant"])] if "variant" in point else []
        parts += [f"{k}={v}" for k, v in point.items() if k != "variant"]
        return ",".join(parts)

    def trial_dir(
        self, out: Path, learner: LearnerName, config: str, seed: int, variant: str = ""
    ) -> Path:
        """The run directory of one trial: OUT[/<learner>][/<variant>]/<config>/seed<k>."""
        parts = [learner] if self.per_learner_dirs else []
        parts += [variant] if variant else []
        return out.joinpath(*parts, config, f"seed{seed}")


#: Named settings a grid's ``variant`` axis takes (`SweepConfig.grid`): ``default`` is the
#: defaults; ``paper-faithful`` the paper's own method where this project's defaults differ
#: (docs/design/SAFE_RL.md): the safety critic on the wrench only, learning every enforced
#: violation as its cost, the paper's distance reward without an energy or flow cost, and
#: episodes held to the config's own budget (no margin).
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper-faithful": {
        "risk_state": "wrench",
        "risk_cost": "enforced",
        "reward": "distance",
        "energy_cost": 0.0,
        "flow_cost": 0.0,
        "budget_margin": 0.0,
    },
}

_SEED_ITEM = re.compile(r"^(\d+)(?:-(\d+))?$")


def parse_seeds(spec: str) -> list[int]:
    """``"0-9"`` -> 0..9, ``"0,3,5"`` -> [0, 3, 5], ``"0-2,7"`` -> [0, 1, 2, 7]. ValueError."""
    items = [s.strip() for s in str(spec).split(",")]
    if not spec or not str(spec).strip() or any(not s for s in items):
        raise ValueError(f"--seeds {spec!r}: expected a range like 0-9 or a list like 0,3,5")
    seeds: list[int] = []
    for item in items:
        m = _SEED_ITEM.match(item)
        if not m:
            raise ValueError(
                f"--seeds {spec!r}: {item!r} is not a seed or a range A-B of seeds >= 0 "
                "(expected e.g. 0-9 or 0,3,5)"
            )
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"--seeds {spec!r}: range {item!r} is empty (end below start)")
        seeds.extend(range(lo, hi + 1))
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise ValueError(f"--seeds {spec!r}: seeds {dup} appear more than once")
    return seeds


def parse_learners(spec: str) -> list[LearnerName]:
    """``"recovery-rl,sac"`` -> ["recovery-rl", "sac"] (names of `TrainConfig.learner`)."""
    items = [s.strip() for s in str(spec).split(",")]
    if not str(spec).strip() or any(not s for s in items):
        raise ValueError(
            f"--learners {spec!r}: expected a comma-separated list of {', '.join(LEARNERS)}"
        )
    for item in items:
        if item not in LEARNERS:
            raise ValueError(
                f"--learners {spec!r}: {item!r} is not a learner; allowed: {', '.join(LEARNERS)}"
            )
    dup = sorted({n for n in items if items.count(n) > 1})
    if dup:
        raise ValueError(f"--learners {spec!r}: learners {dup} appear more than once")
    return [cast(LearnerName, n) for n in items]


def parse_configs(spec: str) -> list[str]:
    """Canonical config names of a comma-separated list (the env's message for unknown ones)."""
    from maze.config import ExperimentConfig

    items = [s.strip() for s in str(spec).split(",")]
    if not spec or not str(spec).strip() or any(not s for s in items):
        raise ValueError(f"--configs {spec!r}: expected a comma-separated list like agnostic,eb8")
    names = []
    for item in items:
        try:
            names.append(ExperimentConfig.parse(item).name)
        except ValueError as e:
            raise ValueError(f"--configs: {e}") from e
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--configs {spec!r}: configs {dup} appear more than once")
    return names

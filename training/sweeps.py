"""`sweep(SweepConfig) -> SweepResult`: every (config, seed) trial of `train` on Ray, one table.

* Learners: one (``trial.learner``, the default), or several side by side (``learners``, e.g.
  ``recovery-rl,sac-lag,sac``): then every (learner, config, seed) is a trial, with the learner
  set in its `TrainConfig`.
* Trials: each (config, seed) is ONE Ray task that calls `training.train` (nothing of the
  training loop is duplicated here). The task runs inside its own placement group of
  ``actors + 1`` one-CPU bundles (on a cluster with GPUs: one bundle of ``actors + 1`` CPUs and
  a GPU, for the GPU learner) that captures the trial's rollout actors and learner, so a trial
  never competes with another for its CPUs. At most ``floor(CPUs / (actors + 1))`` trials run
  at once (no more than GPUs where there are; ``max_parallel`` lowers it); the others queue.
* Run directories: ``OUT/<config>/seed<k>/`` is the trial's run directory
  (`training.rundir`), with ``trial.json`` once it finished (the marker: trial parameters and
  the final counters from the checkpoint); with several learners ``OUT/<learner>/<config>/
  seed<k>/``. Seeds grouped into one learner process (``seeds_per_learner``) are always of one
  learner and config.
* Resumable: a trial with a marker whose parameters match is skipped; a trial with a
  checkpoint but no marker is resumed (or taken as finished when the checkpoint already has
  all its env steps); a trial without either starts afresh (a stale partial
  ``metrics.jsonl`` is removed). A marker or checkpoint written with other parameters is an
  error (use another ``out``).
* Recovery RL trials pre-train on one offline data set, collected once into ``OUT/offline``
  (SAC-Lagrangian and plain SAC trials do not pre-train).
* Table: ``OUT/summary.csv`` and ``OUT/summary.md`` (per learner and config: mean and sample
  standard deviation over seeds of episodes, successes, episodes with each violation type,
  their sum, the success / violation ratio, episodes ended by an (enforced) violation and the
  mean energy drain per episode; and the violations per success, pooled over the seeds),
  ``OUT/trials.csv`` (one row per trial) and ``OUT/summary.png`` (bar charts with sd error
  bars; with several learners grouped by config, one colour per learner). The ratio of a trial
  is ``successes / max(1, force + tank + flow violations)``, a violation counted per episode
  and type (an episode in which the constraint was measured violated at least once). Its
  violations per success are the episodes an enforced violation ended, per success (empty
  without a success); its energy drain is the mean ``energy_used`` (``E_up`` minus the final
  tank energy) of the episode rows of its ``metrics.jsonl``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from maze.config import VIOLATION_TYPES
from training.config import LEARNERS, LearnerName, TrainConfig, learner_name
from training.rundir import RunDir, read_json
from training.stats import markdown_table, mean_sd

DEFAULT_CONFIGS = "agnostic,eb4,eb8,eb10,eb8-ef7"
#: Per-trial quantities summarised over seeds (column stem -> label).
METRICS = {
    "episodes": "episodes",
    "successes": "successes",
    **{f"violations_{k}": f"{k} violations" for k in VIOLATION_TYPES},
    "violations_total": "violations (all types)",
    "success_violation_ratio": "success / violation ratio",
    "terminal_violations": "episodes ended by a violation",
    "energy_per_episode": "energy drain per episode [J]",
}
#: Summary column of the violations per success, pooled over a row's seeds.
PER_SUCCESS = "violations_per_success"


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
        if self.trial.rerun not in (None, "none"):
            raise ValueError(
                f"--rerun={self.trial.rerun!r}: each trial records to "
                "OUT/<config>/seed<k>/training.rrd; a sweep takes --rerun none only"
            )
        self.learner_list()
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

    def trial_dir(self, out: Path, learner: LearnerName, config: str, seed: int) -> Path:
        """The run directory of one trial."""
        if self.per_learner_dirs:
            return out / learner / config / f"seed{seed}"
        return out / config / f"seed{seed}"


@dataclass
class Trial:
    config: str
    seed: int
    dir: Path
    params: dict[str, Any]
    cfg: TrainConfig | None = None  # what to run (None: finished)
    record: dict[str, Any] | None = None  # set once finished (marker contents)
    learner: LearnerName = "recovery-rl"
    label: str = ""  # how progress lines name it (default: its config)

    @property
    def name(self) -> str:
        return self.label or self.config


@dataclass
class SweepResult:
    out: Path
    trials: list[Trial]
    rows: list[dict[str, Any]]  # summary.csv rows
    failures: list[tuple[Trial, str]]


# -- input -----------------------------------------------------------------------------------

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


# -- trials ----------------------------------------------------------------------------------


def energy_per_episode(run_dir: Path) -> float | None:
    """Mean ``energy_used`` [J] of the episode rows of a run's ``metrics.jsonl`` (None without
    any)."""
    path = RunDir(run_dir).metrics
    total, n = 0.0, 0
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue
                e = row.get("energy_used") if isinstance(row, dict) else None
                if row.get("kind") == "episode" and isinstance(e, (int, float)):
                    total, n = total + float(e), n + 1
    except OSError:
        return None
    return total / n if n else None


def trial_record(
    config: str,
    seed: int,
    params: dict[str, Any],
    counters: dict[str, Any],
    run_dir: Path | None = None,
):
    """The marker / table row of a finished trial from its checkpoint counters (and its
    metrics: the energy drain per episode)."""
    viol = {k: int(counters["violations"][k]) for k in VIOLATION_TYPES}
    total = sum(viol.values())
    rec = {
        "learner": learner_name(params),
        "config": config,
        "seed": seed,
        "params": params,
        "episodes": int(counters["episodes"]),
        "successes": int(counters["successes"]),
        **{f"violations_{k}": v for k, v in viol.items()},
        "violations_total": total,
        "terminal_violations": int(counters.get("terminal_violations", 0)),
        "success_violation_ratio": int(counters["successes"]) / max(1, total),
        "updates": int(counters.get("updates", 0)),
        "env_steps_done": int(counters["env_steps"]),
    }
    return complete_record(rec, run_dir)


def complete_record(rec: dict[str, Any], run_dir: Path | None) -> dict[str, Any]:
    """A record with the learner, violations per success and energy drain filled in where it
    has none (a marker written before they were recorded)."""
    rec = dict(rec)
    rec.setdefault("learner", learner_name(rec.get("params", {})))
    succ, ended = int(rec["successes"]), int(rec.get("terminal_violations", 0))
    rec.setdefault(PER_SUCCESS, ended / succ if succ else None)
    if rec.get("energy_per_episode") is None and run_dir is not None:
        rec["energy_per_episode"] = energy_per_episode(run_dir)
    return rec


def _trial_config(sc: SweepConfig, config: str, seed: int, d: Path, resume: bool) -> TrainConfig:
    changes: dict[str, Any] = {
        "config": config,
        "seed": seed,
        "actors": sc.actors_per_trial,
        "env_steps": sc.steps_for(config),
        "out": str(d),
        "progress": False,
        "rerun": "none",
        "resume": str(d) if resume else None,
    }
    if resume:
        changes["pretrain_data"] = None  # a resumed trial was pre-trained when it started
    return sc.trial.replace(**changes)


def plan(sc: SweepConfig, configs: list[str], seeds: list[int], out: Path) -> list[Trial]:
    """Every trial with its state; checks each trial's config and files (ValueError)."""
    from training.trainer import prepare

    learners = sc.learner_list()
    nested = sc.per_learner_dirs
    trials = []
    for learner in learners:
        lc = dataclasses.replace(sc, trial=sc.learner_trial(learner))
        for config in configs:
            steps = sc.steps_for(config)
            params = lc.trial.replace(env_steps=steps).trial_params()
            # `auto` and what it stands for in this sweep train the same run; so do an unset
            # energy cost and the one it resolves to for this config (a checkpoint records
            # the resolved one).
            same = {
                "offline_replay": ("auto", lc.trial.offline_kept),
                "energy_cost": (None, lc.trial.replace(config=config).effective_energy_cost),
            }
            for seed in seeds:
                d = sc.trial_dir(out, learner, config, seed)
                run_dir = RunDir(d)
                label = f"{learner}/{config}" if nested else ""
                t = Trial(config, seed, d, params, learner=learner, label=label)
                if run_dir.marker.is_file():
                    rec = read_json(run_dir.marker)
                    _check_params(d, rec.get("params", {}), params, same)
                    t.record = complete_record(rec, d)
                elif run_dir.has_checkpoint():
                    meta = run_dir.read_meta()
                    run_meta, counters = meta["extra"]["run"], meta["extra"]["counters"]
                    _check_params(d, {**run_meta, "env_steps": None}, params, same)
                    done = int(counters["env_steps"])
                    if done == steps:  # finished, but the marker was not written
                        t.record = trial_record(config, seed, params, counters, d)
                    elif done > steps:
                        raise ValueError(
                            f"{d} holds a run of {done} env steps, more than the sweep's "
                            f"{steps} for {config}; use another --out"
                        )
                    else:
                        t.cfg = _trial_config(lc, config, seed, d, resume=True)
                else:
                    # A trial that stopped before its first checkpoint starts again from
                    # nothing.
                    run_dir.metrics.unlink(missing_ok=True)
                    t.cfg = _trial_config(lc, config, seed, d, resume=False)
                if t.cfg is not None:
                    prepare(t.cfg)  # the trial's own checks, before any work
                trials.append(t)
    return trials


def _check_params(
    run_dir: Path,
    have: dict[str, Any],
    want: dict[str, Any],
    same: dict[str, tuple[Any, Any]] | None = None,
) -> None:
    """ValueError naming the first option whose recorded value differs from this sweep's;
    `same` maps an option to (value, what it stands for here), compared as equal; the
    recorded learner is read as `learner_name` reads it (older markers name plain SAC apart)."""
    aliases = same or {}
    have = {**have, "learner": learner_name(have)}
    for k, b in want.items():
        if have.get(k) is None:  # not recorded (env_steps of a checkpoint: checked apart)
            continue
        a = have[k]
        if k in aliases:
            alias, meant = aliases[k]
            a, b = (meant if a == alias else a), (meant if b == alias else b)
        same = math.isclose(float(a), float(b)) if isinstance(b, float) else a == b
        if not same:
            flag = k.replace("_", "-")
            raise ValueError(
                f"{run_dir} was trained with {flag}={a!r}, this sweep asks for {flag}={b!r}; "
                "use another --out (or the same options)"
            )


def run_trial(cfg: TrainConfig, config: str, seed: int, params: dict[str, Any]) -> dict:
    """One trial (runs as a Ray task): `train`, then the marker. Returns the trial's record."""
    from training.trainer import train

    run_dir = RunDir(cfg.out or "")
    result = train(cfg)
    if result.interrupted:
        raise RuntimeError(f"train {config} seed {seed} was interrupted")
    meta = run_dir.read_meta()
    record = trial_record(config, seed, params, meta["extra"]["counters"], run_dir.path)
    run_dir.write_marker(record)
    return record


def run_group(
    cfgs: list[TrainConfig],
    trials: list[tuple[str, int]],
    params: dict[str, Any],
    rollout_cpus: float,
) -> list[dict]:
    """Several seeds of one config in one learner (runs as a Ray task): `train_group`, then
    each trial's marker. Returns the trials' records, in order."""
    from training.trainer import train_group

    results = train_group(cfgs, rollout_cpus=rollout_cpus)
    records = []
    for cfg, (config, seed), result in zip(cfgs, trials, results, strict=True):
        if result.interrupted:
            raise RuntimeError(f"train {config} seed {seed} was interrupted")
        run_dir = RunDir(cfg.out or "")
        meta = run_dir.read_meta()
        record = trial_record(config, seed, params, meta["extra"]["counters"], run_dir.path)
        run_dir.write_marker(record)
        records.append(record)
    return records


def learner_units(todo: list[Trial], seeds_per_learner: int) -> list[list[Trial]]:
    """The trials grouped into learners: seeds of one (learner, config) that start together
    (all fresh, or all resumed from the same env step), at most `seeds_per_learner` per
    learner."""
    buckets: dict[tuple[str, str, int], list[Trial]] = {}
    for t in todo:
        assert t.cfg is not None
        start = -1
        if t.cfg.resume is not None:
            start = int(RunDir(t.dir).read_meta()["extra"]["counters"]["env_steps"])
        buckets.setdefault((t.learner, t.config, start), []).append(t)
    units = []
    for trials in buckets.values():
        for k in range(0, len(trials), seeds_per_learner):
            units.append(trials[k : k + seeds_per_learner])
    return units


# -- the sweep -------------------------------------------------------------------------------


def sweep(sc: SweepConfig) -> SweepResult:
    """Run every unfinished trial, then write the table and figure; see the module docstring.
    A failed trial does not stop the others (`SweepResult.failures`)."""
    configs, seeds = sc.validate()
    learners = sc.learner_list()
    out = Path(sc.out).resolve()
    shared = any(sc.learner_trial(n).pretrain_source == "auto" for n in learners)
    if shared:
        sc = dataclasses.replace(sc, trial=sc.trial.replace(pretrain_data="none"))
    trials = plan(sc, configs, seeds, out)  # all checks before Ray starts
    fresh = [t for t in trials if t.cfg is not None and t.cfg.resume is None]
    if shared and any(t.learner == "recovery-rl" for t in fresh):
        # Recovery RL pre-trains on offline data: one data set for every trial, collected
        # once into OUT/offline (reused when there), each trial reading its own labels.
        data = _offline_data(out, sc)
        sc = dataclasses.replace(sc, trial=sc.trial.replace(pretrain_data=str(data)))
        trials = plan(sc, configs, seeds, out)
    todo = [t for t in trials if t.record is None]
    size = f"{len(configs)} configs x {len(seeds)} seeds"
    if sc.per_learner_dirs:
        size = f"{len(learners)} learners x {size}"
    print(
        f"sweep {size} = {len(trials)} trials in {out}: "
        f"{len(trials) - len(todo)} finished (skipped), {len(todo)} to run",
        file=sys.stderr,
    )
    for t in trials:
        if t.record is not None and not RunDir(t.dir).marker.is_file():
            RunDir(t.dir).write_marker(t.record)
    failures = _run_trials(sc, todo) if todo else []
    done = [t for t in trials if t.record is not None]
    rows = write_table(done, configs, out, learners) if done else []
    return SweepResult(out, trials, rows, failures)


def _offline_data(out: Path, sc: SweepConfig) -> Path:
    data = out / "offline"
    if not data.exists():
        from offline_data.collect import collect
        from training.session import ray_session

        n = sc.trial.pretrain_transitions
        print(
            f"sweep: collecting {n} offline transitions into {data} (shared by every "
            "trial's pre-training)",
            file=sys.stderr,
        )
        with ray_session():
            workers = max(1, min(2, os.cpu_count() or 1))
            collect(n, data, workers=workers, seed=0, progress=True, setpoint=sc.trial.setpoint)
    return data


def _run_trials(sc: SweepConfig, todo: list[Trial]) -> list[tuple[Trial, str]]:
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    from training.session import ray_session

    failures: list[tuple[Trial, str]] = []
    with ray_session() as session:
        cpus, gpus = session.cpus, session.gpus
        per_trial = sc.actors_per_trial + 1
        if per_trial > cpus:
            raise ValueError(
                f"a trial needs {per_trial} CPUs ({sc.actors_per_trial} rollout actors + the "
                f"learner), more than the {cpus} CPU(s) Ray offers"
            )
        parallel = cpus // per_trial
        if gpus:
            parallel = min(parallel, gpus)  # the learner takes a GPU where there is one
        if sc.max_parallel:
            parallel = min(parallel, sc.max_parallel)
        if gpus:
            # One bundle, so that no rollout actor can take the CPU next to the GPU (the trial
            # then runs on one node).
            bundles = [{"CPU": per_trial, "GPU": 1}]
            fits = any(
                n.get("Alive")
                and n.get("Resources", {}).get("CPU", 0) >= per_trial
                and n.get("Resources", {}).get("GPU", 0) >= 1
                for n in ray.nodes()
            )
            if not fits:
                raise ValueError(
                    f"no Ray node has {per_trial} CPUs and a GPU for one trial "
                    "(the learner takes a GPU where the cluster has one)"
                )
        else:
            bundles = [{"CPU": 1}] * per_trial
        solo = ray.remote(num_cpus=0, max_retries=0)(run_trial)
        grouped = ray.remote(num_cpus=0, max_retries=0)(run_group)
        units = learner_units(todo, sc.seeds_per_learner)
        print(
            f"sweep: {cpus} CPUs, {gpus} GPUs, {per_trial} CPUs per learner, at most "
            f"{parallel} learners at once; {len(todo)} trials in {len(units)} learners "
            f"(up to {sc.seeds_per_learner} seeds each)",
            file=sys.stderr,
        )
        queue = list(units)
        inflight: dict[Any, tuple[list[Trial], Any, float]] = {}
        n_done = 0
        while queue or inflight:
            while queue and len(inflight) < parallel:
                unit = queue.pop(0)
                pg = placement_group(bundles, strategy="PACK")
                strategy = PlacementGroupSchedulingStrategy(
                    pg, placement_group_capture_child_tasks=True
                )
                if len(unit) == 1:
                    t = unit[0]
                    ref = solo.options(scheduling_strategy=strategy).remote(
                        t.cfg, t.config, t.seed, t.params
                    )
                else:
                    # The group's rollout actors share the trial's actor CPUs.
                    share = 1.0 / len(unit)
                    ref = grouped.options(scheduling_strategy=strategy).remote(
                        [t.cfg for t in unit],
                        [(t.config, t.seed) for t in unit],
                        unit[0].params,
                        share,
                    )
                inflight[ref] = (unit, pg, time.perf_counter())
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                unit, pg, t0 = inflight.pop(ref)
                try:
                    out = ray.get(ref)
                    records = [out] if len(unit) == 1 else out
                    for t, rec in zip(unit, records, strict=True):
                        t.record = rec
                    msgs = [
                        f"{t.record['successes']} successes, "
                        f"{t.record['violations_total']} violations"
                        for t in unit
                    ]
                except Exception as e:  # a failed learner does not stop the others
                    failures += [(t, f"{type(e).__name__}: {e}") for t in unit]
                    msgs = ["FAILED"] * len(unit)
                finally:
                    remove_placement_group(pg)
                for t, msg in zip(unit, msgs, strict=True):
                    n_done += 1
                    print(
                        f"sweep [{n_done}/{len(todo)}] {t.name} seed {t.seed}: {msg} "
                        f"({time.perf_counter() - t0:.0f} s)",
                        file=sys.stderr,
                    )
    return failures


# -- table and figure ------------------------------------------------------------------------


def summarize(
    trials: list[Trial], configs: list[str], learners: list[str] | None = None
) -> list[dict[str, Any]]:
    """One row per (learner, config): configs in `configs` order, each config's learners in
    `learners` order (default: as the trials come), pairs without a finished trial left out."""
    if learners is None:
        learners = list(dict.fromkeys(t.learner for t in trials))
    rows = []
    for config in configs:
        for learner in learners:
            recs = [
                t.record
                for t in trials
                if t.config == config and t.learner == learner and t.record is not None
            ]
            if not recs:
                continue
            row: dict[str, Any] = {"learner": learner, "config": config, "seeds": len(recs)}
            for key in METRICS:
                mean, sd = mean_sd([float(r[key]) for r in recs if r.get(key) is not None])
                row[f"{key}_mean"] = mean
                row[f"{key}_sd"] = sd
            succ = sum(int(r["successes"]) for r in recs)
            ended = sum(int(r.get("terminal_violations", 0)) for r in recs)
            row[PER_SUCCESS] = ended / succ if succ else None
            rows.append(row)
    return rows


def summary_columns() -> list[str]:
    return [
        "learner",
        "config",
        "seeds",
        *(f"{k}_{s}" for k in METRICS for s in ("mean", "sd")),
        PER_SUCCESS,
    ]


def _cell(v: Any) -> Any:
    """A CSV cell: floats to 6 significant digits, None and NaN empty."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.6g}" if isinstance(v, float) else v


def write_table(
    trials: list[Trial], configs: list[str], out: Path, learners: list[str] | None = None
) -> list[dict[str, Any]]:
    if learners is None:
        learners = list(dict.fromkeys(t.learner for t in trials))
    rows = summarize(trials, configs, learners)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "summary.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=summary_columns())
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(v) for k, v in r.items()})
    trial_cols = ["learner", "config", "seed", "env_steps_done", "updates", *METRICS, PER_SUCCESS]
    with open(out / "trials.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=trial_cols, extrasaction="ignore")
        w.writeheader()
        order = sorted(
            trials,
            key=lambda t: (configs.index(t.config), learners.index(t.learner), t.seed),
        )
        for t in order:
            assert t.record is not None
            w.writerow({k: _cell(t.record.get(k)) for k in trial_cols})
    seeds = sorted({t.seed for t in trials})
    digits = {"success_violation_ratio": 3, "energy_per_episode": 2}
    cells = []
    for r in rows:
        line = [r["learner"], r["config"], str(r["seeds"])]
        for k in METRICS:
            d = digits.get(k, 1)
            mean, sd = r[f"{k}_mean"], r[f"{k}_sd"]
            line.append("-" if math.isnan(mean) else f"{mean:.{d}f} ± {sd:.{d}f}")
        line.append("-" if r[PER_SUCCESS] is None else f"{r[PER_SUCCESS]:.2f}")
        cells.append(line)
    who = f"learners {', '.join(learners)}; " if len(learners) > 1 else ""
    steps = sorted({int(t.params["env_steps"]) for t in trials})
    per_trial = (
        f"{steps[0]} env steps per trial"
        if len(steps) == 1
        else "env steps per trial: "
        + ", ".join(
            f"{c} {s}"
            for c, s in dict.fromkeys((t.config, int(t.params["env_steps"])) for t in trials)
        )
    )
    lines = [
        f"Sweep over seeds {seeds} ({who}{per_trial}): "
        "mean ± sd over seeds; violations per success: episodes ended by a violation per "
        "success, over all seeds ('-': no success)",
        "",
        *markdown_table(
            ["learner", "config", "seeds", *METRICS.values(), "violations per success"], cells
        ),
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    if len(learners) > 1:
        plot_learners(rows, learners, out / "summary.png")
    else:
        plot(rows, out / "summary.png")
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Three bar charts with sd error bars: successes, violations by type, ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["config"] for r in rows]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(4 + 2.2 * len(names), 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}

    ax = axes[0]
    ax.bar(
        x,
        [r["successes_mean"] for r in rows],
        yerr=[r["successes_sd"] for r in rows],
        color="tab:green",
        **kw,
    )
    ax.set_title("successes")

    ax = axes[1]
    width = 0.8 / len(VIOLATION_TYPES)
    colors = {"force": "tab:red", "tank": "tab:orange", "flow": "tab:purple"}
    for j, k in enumerate(VIOLATION_TYPES):
        ax.bar(
            x + (j - (len(VIOLATION_TYPES) - 1) / 2) * width,
            [r[f"violations_{k}_mean"] for r in rows],
            yerr=[r[f"violations_{k}_sd"] for r in rows],
            width=width,
            label=k,
            color=colors[k],
            **kw,
        )
    ax.set_title("violations by type")
    ax.legend(fontsize=8)

    ax = axes[2]
    ratio_mean = [r["success_violation_ratio_mean"] for r in rows]
    ratio_sd = [r["success_violation_ratio_sd"] for r in rows]
    ax.bar(x, ratio_mean, yerr=ratio_sd, color="tab:blue", **kw)
    ax.set_title("success / violation ratio")

    n = max(r["seeds"] for r in rows)
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"training episodes per config (mean ± sd over up to {n} seeds)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Bar colour of each learner in the learners' figure.
LEARNER_COLORS = {"recovery-rl": "tab:blue", "sac-lag": "tab:orange", "sac": "tab:gray"}


def plot_learners(rows: list[dict[str, Any]], learners: list[str], path: Path) -> None:
    """The learners side by side: four bar charts (successes, episodes ended by a violation,
    violations per success, energy drain per episode), bars grouped by config, one colour per
    learner, sd error bars over seeds (none for the pooled violations per success)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    configs = list(dict.fromkeys(r["config"] for r in rows))
    by = {(r["learner"], r["config"]): r for r in rows}
    x = np.arange(len(configs))
    width = 0.8 / len(learners)
    panels = [
        ("successes", "successes"),
        ("terminal_violations", "episodes ended\nby a violation"),
        (PER_SUCCESS, "violations\nper success"),
        ("energy_per_episode", "energy drain\nper episode [J]"),
    ]
    # At least 3.2 in per panel, so that the titles do not run into each other.
    width_in = max(3.2, 0.9 + 0.5 * len(configs) * len(learners)) * len(panels) + 1.5
    fig, axes = plt.subplots(1, len(panels), figsize=(width_in, 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}
    for ax, (key, title) in zip(axes, panels, strict=True):
        for j, learner in enumerate(learners):
            pos = x + (j - (len(learners) - 1) / 2) * width
            bars = []  # (position, mean, sd) of the configs this learner has a value for
            for xp, c in zip(pos, configs, strict=True):
                r = by.get((learner, c))
                if key == PER_SUCCESS:
                    v = None if r is None else r[PER_SUCCESS]
                    m, sd = (math.nan if v is None else v), 0.0
                else:
                    m, sd = (math.nan, 0.0) if r is None else (r[f"{key}_mean"], r[f"{key}_sd"])
                if math.isnan(m):  # no such trial, or no success: no bar, say so
                    ax.text(xp, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
                else:
                    bars.append((xp, m, 0.0 if math.isnan(sd) else sd))
            ax.bar(
                [b[0] for b in bars],
                [b[1] for b in bars],
                yerr=None if key == PER_SUCCESS else [b[2] for b in bars],
                width=width,
                label=learner,
                color=LEARNER_COLORS.get(learner, f"C{j}"),
                **kw,
            )
        ax.set_title(title)
        ax.set_xticks(x, configs, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    n = max(r["seeds"] for r in rows)
    fig.suptitle(f"training episodes per config and learner (mean ± sd over up to {n} seeds)")
    fig.savefig(path, dpi=110)
    plt.close(fig)

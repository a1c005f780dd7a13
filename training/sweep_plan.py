"""The plan of a sweep: its trials (one per learner, config and seed) with their state
(finished, to resume, to start), each trial's training config, the markers of finished trials,
and the variants of a grid; `training.sweep_schedule` runs them."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from maze.config import VIOLATION_TYPES
from training.config import LearnerName, TrainConfig, learner_name
from training.rundir import RunDir, read_json
from training.sweep_config import SweepConfig

if TYPE_CHECKING:
    pass

#: Summary column of the violations per success, pooled over a row's seeds.
PER_SUCCESS = "violations_per_success"


@dataclass
class Trial:
    """One (learner, config, seed) of a sweep: its run directory, the parameters it trains
    with, and what is left to do (`cfg`) or what it gave (`record`)."""

    config: str
    seed: int
    dir: Path
    params: dict[str, Any]
    cfg: TrainConfig | None = None  # what to run (None: finished)
    record: dict[str, Any] | None = None  # set once finished (marker contents)
    learner: LearnerName = "recovery-rl"
    label: str = ""  # how progress lines name it (default: its config)
    variant: str = ""  # its grid point, ``option=value,...`` ("" without a grid)

    @property
    def name(self) -> str:
        return self.label or self.config


def episode_rows(run_dir: Path) -> list[dict[str, Any]]:
    """The episode rows of a run's ``metrics.jsonl``, in the file's order ([] without the
    file; a line cut short by a crash is left out)."""
    rows = []
    try:
        with open(RunDir(run_dir).metrics, encoding="utf-8") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(row, dict) and row.get("kind") == "episode":
                    rows.append(row)
    except OSError:
        return []
    return rows


def energy_per_episode(run_dir: Path) -> float | None:
    """Mean ``energy_used`` [J] of the episode rows of a run's ``metrics.jsonl`` (None without
    any)."""
    used = [float(e) for r in episode_rows(run_dir)
            if isinstance(e := r.get("energy_used"), (int, float))]  # fmt: skip
    return sum(used) / len(used) if used else None


#: The env steps between two rows of a trial's cumulative training counts (``counts.csv``).
COUNTS_EVERY = 1000
#: What the counts add up, per episode row of ``metrics.jsonl``.
COUNTED = ("episodes", "successes", *(f"violations_{k}" for k in VIOLATION_TYPES))


def training_counts(run_dir: Path, every: int = COUNTS_EVERY) -> list[dict[str, int]]:
    """A run's training episodes, successes and violations (measured, per type) added up
    over its ``metrics.jsonl`` episode rows, at every `every` env steps up to its last episode
    ([] without any). Configs trained for different lengths compare at a common length with
    them."""
    eps = [r for r in episode_rows(run_dir) if isinstance(r.get("env_steps"), (int, float))]
    eps.sort(key=lambda r: int(r["env_steps"]))
    if not eps:
        return []
    out, i = [], 0
    total = dict.fromkeys(COUNTED, 0)
    last = int(eps[-1]["env_steps"])
    for mark in range(every, last + every, every):
        while i < len(eps) and int(eps[i]["env_steps"]) <= mark:
            e = eps[i]
            total["episodes"] += 1
            total["successes"] += int(bool(e.get("success")))
            for k in VIOLATION_TYPES:
                total[f"violations_{k}"] += int(bool(e.get(f"violation_{k}")))
            i += 1
        out.append({"env_steps": mark, **total})
    return out


def trial_record(
    config: str,
    seed: int,
    params: dict[str, Any],
    counters: dict[str, Any],
    run_dir: Path | None = None,
) -> dict[str, Any]:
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
        "rerun": None if sc.record else "none",  # None: the run's own training.rrd
        "resume": str(d) if resume else None,
    }
    if resume:
        changes["pretrain_data"] = None  # a resumed trial was pre-trained when it started
    elif sc.trial.pretrain_data not in (None, "auto", "none"):
        # A trial runs in its own working directory: a relative data path would not be found.
        changes["pretrain_data"] = str(Path(sc.trial.pretrain_data).resolve())
    return sc.trial.replace(**changes)


def plan(sc: SweepConfig, configs: list[str], seeds: list[int], out: Path) -> list[Trial]:
    """Every trial with its state; checks each trial's config and files (ValueError)."""
    from training.trainer import prepare

    nested = sc.per_learner_dirs
    trials = []
    for learner, point in [(n, p) for n in sc.learner_list() for p in sc.grid_points()]:
        lc = dataclasses.replace(
            sc, trial=sc.learner_trial(learner).replace(**sc.point_settings(point))
        )
        variant = sc.variant(point)
        for config in configs:
            steps = sc.steps_for(config)
            params = lc.trial.replace(env_steps=steps).trial_params()
            # `auto` and what it stands for in this sweep train the same run; so do an unset
            # energy cost and the one it resolves to for this config (a checkpoint records
            # the resolved one).
            here = lc.trial.replace(config=config)
            same = {
                "offline_replay": ("auto", lc.trial.offline_kept),
                "energy_cost": (None, here.effective_energy_cost),
            }
            # A flow cost has no effect where no flow limit is enforced: the run records the
            # one it trains with (0 there), and so does the trial.
            params["flow_cost"] = here.effective_flow_cost
            for seed in seeds:
                d = sc.trial_dir(out, learner, config, seed, variant)
                run_dir = RunDir(d)
                label = "/".join([*([learner] if nested else []), *filter(None, [variant])])
                label = f"{label}/{config}" if label else ""
                t = Trial(config, seed, d, params, learner=learner, label=label, variant=variant)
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

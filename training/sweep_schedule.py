"""Running a sweep's trials as a Ray Tune experiment: `run_trials` takes the sweep's trials and
reports each one as it finishes; nothing else of the sweep depends on how they are scheduled.

* One Tune trial per learner: the seeds of one learner and config, up to
  ``seeds_per_learner``, trained together by `training.train_group` (`train_unit`, the
  trainable). Its resources are a placement group of one CPU bundle per rollout actor and one
  for the learner (on a cluster with GPUs: one bundle of all its CPUs and a GPU); the trainable
  itself holds none, and the rollout actors and learner it starts run inside the group.
* Checkpoints: every checkpoint the run writes (``checkpoint_every`` updates, and the last)
  is reported to Tune with a copy of each seed's checkpoint directory and ``metrics.jsonl``.
  Tune keeps them in its storage (``--storage``, by default OUT/tune: a local directory, an NFS
  path or any URI Tune takes), so a trial needs no file system shared with the driver.
* Failures: a trial whose node or process dies restarts (up to ``max_failures`` times,
  anywhere in the cluster) from its last reported checkpoint, with this project's exact resume
  (counters, buffers, optimiser, every actor's stream). A run directory that holds a later
  checkpoint than Tune's (the same file system) is resumed from its own.
* Restoring: the experiment is named after the sweep's trials (``tune-<digest>``), so running
  the same sweep again after its driver died restores it (`Tuner.restore`): finished trials stay
  finished, the others continue from their checkpoints. A trial finished before (its
  ``trial.json`` marker) returns at once.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from training.config import TrainConfig
from training.rundir import RunDir, read_json
from training.sweep_config import SweepConfig
from training.sweep_plan import Trial, trial_record

#: Called once per finished trial with the trial (its `record` set when it succeeded), the
#: error (None on success) and the seconds its learner ran.
OnFinished = Callable[[Trial, str | None, float], None]

#: The files of a run directory that a Tune checkpoint carries: what `--resume` needs.
_SNAPSHOT_FILES = ("metrics.jsonl",)
_SNAPSHOT_DIRS = ("checkpoint",)


def run_trials(
    sc: SweepConfig, trials: list[Trial], on_finished: OnFinished
) -> list[tuple[Trial, str]]:
    """Run every trial of `trials` that has no record yet as a Tune experiment in
    ``sc.storage`` (default OUT/tune); returns the failed trials with their errors. A failed
    learner does not stop the others. ValueError when one trial does not fit the cluster."""
    from ray import tune

    from training.session import ray_session

    units = learner_units(trials, sc.seeds_per_learner)
    if all(t.record is not None for u in units for t in u):
        return []
    with ray_session() as session:
        per_trial = sc.actors_per_trial + 1
        parallel = _parallel_learners(sc, per_trial, session.cpus, session.gpus)
        specs = {spec["name"]: spec for spec in map(unit_spec, units)}
        # The specs travel through the object store; the trials are named by their key.
        trainable = tune.with_resources(
            tune.with_parameters(train_unit, specs=specs),
            tune.PlacementGroupFactory(_bundles(per_trial, session.gpus)),
        )
        storage, name = _experiment(sc, units)
        print(
            f"sweep: {session.cpus} CPUs, {session.gpus} GPUs, {per_trial} CPUs per learner, at "
            f"most {parallel} learners at once; {len(units)} learners (up to "
            f"{sc.seeds_per_learner} seeds each) as the Tune experiment {storage}/{name}",
            file=sys.stderr,
        )
        tuner = _tuner(sc, trainable, list(specs), storage, name, parallel)
        results = tuner.fit()
        return _collect(units, results, on_finished)


def learner_units(trials: list[Trial], seeds_per_learner: int) -> list[list[Trial]]:
    """The trials grouped into learners: seeds of one (learner, config) in sweep order, at most
    `seeds_per_learner` per learner. Finished trials are kept in their unit, so that the units,
    and the experiment's name, are the same each time the sweep runs."""
    buckets: dict[tuple[str, str, str], list[Trial]] = {}
    for t in trials:
        buckets.setdefault((t.learner, t.variant, t.config), []).append(t)
    return [
        ts[k : k + seeds_per_learner]
        for ts in buckets.values()
        for k in range(0, len(ts), seeds_per_learner)
    ]


def _parallel_learners(sc: SweepConfig, per_trial: int, cpus: int, gpus: int) -> int:
    """How many learners run at once (ValueError when one trial needs more CPUs than Ray
    offers)."""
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
    return parallel


def _bundles(per_trial: int, gpus: int) -> list[dict[str, float]]:
    """The placement group of one learner, after the trainable's own empty bundle (it holds
    no resources; Tune then starts it inside the group, which captures what it starts).
    ValueError when no node can hold the one bundle of a GPU learner."""
    if not gpus:
        return [{"CPU": 0}] + [{"CPU": 1}] * per_trial
    import ray

    # One bundle, so that no rollout actor can take the CPU next to the GPU (the trial then
    # runs on one node).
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
    return [{"CPU": 0}, {"CPU": per_trial, "GPU": 1}]


# -- the experiment ------------------------------------------------------------------------


def unit_spec(unit: list[Trial]) -> dict[str, Any]:
    """What the trainable needs of one learner, as plain data (Tune stores it)."""
    seeds = []
    for t in unit:
        cfg = t.cfg if t.cfg is not None else TrainConfig(config=t.config, seed=t.seed)
        seeds.append(
            {
                "learner": t.learner,
                "variant": t.variant,
                "config": t.config,
                "seed": t.seed,
                "dir": str(t.dir),
                "params": t.params,
                "cfg": cfg.replace(resume=None).to_dict(),
            }
        )
    name = unit[0].name + " seeds " + ",".join(str(t.seed) for t in unit)
    return {"name": name, "seeds": seeds}


def _experiment(sc: SweepConfig, units: list[list[Trial]]) -> tuple[str, str]:
    """Where the experiment is stored and its name: ``tune-<digest>`` of every trial's
    learner, config, seed, directory and parameters."""
    storage = sc.storage or str(Path(sc.out).resolve() / "tune")
    keys = [
        [t.learner, t.variant, t.config, t.seed, str(t.dir), t.params, sc.actors_per_trial]
        for u in units
        for t in u
    ]
    digest = hashlib.sha256(json.dumps(keys, sort_keys=True, default=str).encode()).hexdigest()
    return storage, f"tune-{digest[:12]}"


def _tuner(
    sc: SweepConfig,
    trainable: Any,
    names: list[str],
    storage: str,
    name: str,
    parallel: int,
) -> Any:
    """A new Tune experiment over `units`, or the one of an earlier run of this sweep."""
    from ray import tune

    path = storage.rstrip("/") + "/" + name
    if tune.Tuner.can_restore(path):
        print(f"sweep: restoring the Tune experiment {path}", file=sys.stderr)
        return tune.Tuner.restore(path, trainable=trainable, resume_errored=True)
    return tune.Tuner(
        trainable,
        param_space={"trial": tune.grid_search(names)},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=parallel,
            reuse_actors=False,
            trial_dirname_creator=_trial_dirname,
        ),
        run_config=tune.RunConfig(
            name=name,
            storage_path=storage,
            failure_config=tune.FailureConfig(max_failures=sc.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
            callbacks=logger_callbacks(sc.logger, name),
            progress_reporter=tune.CLIReporter(
                metric_columns=["env_steps", "updates", "episodes", "successes", "violations"],
                parameter_columns=["trial"],
                max_report_frequency=30,
            ),
            verbose=1,
        ),
    )


def logger_callbacks(logger: str, experiment: str) -> list[Any]:
    """Tune's logger callback for `logger` ("wandb", "mlflow"; none for "none"). ValueError
    naming the package to install when it is missing."""
    if logger == "none":
        return []
    import importlib.util

    if importlib.util.find_spec(logger) is None:
        raise ValueError(f"--logger {logger} needs the {logger} package: pip install {logger}")
    if logger == "wandb":
        from ray.air.integrations.wandb import WandbLoggerCallback

        return [WandbLoggerCallback(project="passive-rl", group=experiment)]
    from ray.air.integrations.mlflow import MLflowLoggerCallback

    return [MLflowLoggerCallback(experiment_name=experiment)]


def _collect(
    units: list[list[Trial]], results: Any, on_finished: OnFinished
) -> list[tuple[Trial, str]]:
    """Each trial's record (from its marker, or the final checkpoint where the run directory is
    not on this file system), reported; returns the trials that failed with their errors."""
    by_name = {unit_spec(u)["name"]: u for u in units}
    failures: list[tuple[Trial, str]] = []
    for result in results:
        unit = by_name.get(result.config["trial"])
        if unit is None:
            continue
        seconds = float(result.metrics.get("time_total_s", 0.0) or 0.0) if result.metrics else 0.0
        if result.checkpoint is not None:
            with result.checkpoint.as_directory() as d:
                install_snapshot(Path(d), unit)
        for t in unit:
            if t.record is not None:
                continue
            err = None
            marker = RunDir(t.dir).marker
            if marker.is_file():
                t.record = read_json(marker)
            else:
                err = _error(result)
                failures.append((t, err))
            on_finished(t, err, seconds)
    return failures


def _error(result: Any) -> str:
    e = result.error
    if e is None:
        return "the trial ended without a record"
    return f"{type(e).__name__}: {e}"


# -- the trainable ------------------------------------------------------------------------


def _trial_dirname(trial: Any) -> str:
    """A trial's directory in the experiment: its id and key (Tune's default spells out every
    parameter)."""
    key = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(trial.config.get("trial", "")))
    return f"{trial.trial_id}_{key}"[:80]


def train_unit(config: dict[str, Any], specs: dict[str, dict[str, Any]]) -> None:
    """The Tune trainable: train one learner's seeds (``specs[config["trial"]]``) to their env
    steps, reporting each checkpoint; restarted by Tune from its last one."""
    from ray import tune

    spec = specs[config["trial"]]
    seeds = spec["seeds"]
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as d:
            install_snapshot(Path(d), seeds)
    todo = [s for s in seeds if not RunDir(s["dir"]).marker.is_file()]
    # Seeds that start together (all fresh, or resumed from one env step) share a learner.
    starts: dict[int, list[dict[str, Any]]] = {}
    for s in todo:
        starts.setdefault(_start_step(s), []).append(s)
    for group in starts.values():
        _train_group(group, len(seeds))
    tune.report(_metrics(seeds), checkpoint=_snapshot(seeds))


def _start_step(seed: dict[str, Any]) -> int:
    run_dir = RunDir(seed["dir"])
    if not run_dir.has_checkpoint():
        return -1
    return int(run_dir.read_meta()["extra"]["counters"]["env_steps"])


def _train_group(group: list[dict[str, Any]], unit_size: int) -> None:
    """`train_group` of seeds that start together, reporting each checkpoint; then each
    seed's marker."""
    from ray import tune

    from training.trainer import train_group

    cfgs = []
    for s in group:
        cfg = TrainConfig(**s["cfg"])
        if RunDir(s["dir"]).has_checkpoint():
            # A resumed run was pre-trained when it started.
            cfg = cfg.replace(resume=s["dir"], pretrain_data=None)
        cfgs.append(cfg)
    written: set[int] = set()

    def on_checkpoint(lane: int) -> None:
        written.add(lane)
        if len(written) == len(group):  # every seed of the learner is at this checkpoint
            written.clear()
            tune.report(_metrics(group), checkpoint=_snapshot(group))

    # The group's rollout actors share the trial's actor CPUs.
    share = None if unit_size == 1 else 1.0 / unit_size
    results = train_group(cfgs, rollout_cpus=share, on_checkpoint=on_checkpoint)
    for s, result in zip(group, results, strict=True):
        if result.interrupted:
            raise RuntimeError(f"train {s['config']} seed {s['seed']} was interrupted")
        run_dir = RunDir(s["dir"])
        counters = run_dir.read_meta()["extra"]["counters"]
        record = trial_record(s["config"], s["seed"], s["params"], counters, run_dir.path)
        run_dir.write_marker(record)


def _metrics(seeds: list[dict[str, Any]]) -> dict[str, Any]:
    """What the trial table shows: the sums over the learner's seeds of their last
    checkpoint's counters."""
    total = {"env_steps": 0, "updates": 0, "episodes": 0, "successes": 0, "violations": 0}
    for s in seeds:
        run_dir = RunDir(s["dir"])
        if not run_dir.has_checkpoint():
            continue
        c = run_dir.read_meta()["extra"]["counters"]
        total["env_steps"] += int(c["env_steps"])
        total["updates"] += int(c.get("updates", 0))
        total["episodes"] += int(c["episodes"])
        total["successes"] += int(c["successes"])
        total["violations"] += int(c.get("terminal_violations", 0))
    return total


def _snapshot(seeds: list[dict[str, Any]]) -> Any:
    """A Tune checkpoint of the seeds' run directories: each one's checkpoint, metrics and
    marker under ``seed<k>/`` (hard links where the file system has them: a checkpoint's
    files are replaced, never written in place)."""
    from ray.tune import Checkpoint

    root = Path(tempfile.mkdtemp(prefix="passive-rl-snapshot-"))
    for s in seeds:
        src, dst = Path(s["dir"]), root / _key(s)
        dst.mkdir(parents=True)
        for name in (*_SNAPSHOT_FILES, RunDir(src).marker.name):
            if (src / name).is_file():
                shutil.copy2(src / name, dst / name)  # metrics.jsonl is still appended to
        for name in _SNAPSHOT_DIRS:
            if (src / name).is_dir():
                shutil.copytree(src / name, dst / name, copy_function=_link_or_copy)
    return Checkpoint.from_directory(str(root))


def _link_or_copy(src: str, dst: str) -> None:
    try:
        Path(dst).hardlink_to(src)
    except OSError:
        shutil.copy2(src, dst)


def _key(seed: dict[str, Any] | Trial) -> str:
    if isinstance(seed, Trial):
        parts = [seed.learner, seed.variant, seed.config, f"seed{seed.seed}"]
    else:
        parts = [seed["learner"], seed["variant"], seed["config"], f"seed{seed['seed']}"]
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", "-".join(filter(None, parts)))


def install_snapshot(root: Path, seeds: list[dict[str, Any]] | list[Trial]) -> None:
    """Put each seed's files from a Tune checkpoint into its run directory, unless the run
    directory already holds as many env steps or more (it is on this file system and went
    on after the checkpoint was reported, or it is the same)."""
    for s in seeds:
        src = root / _key(s)
        if not src.is_dir():
            continue
        dst = Path(s.dir if isinstance(s, Trial) else s["dir"])
        if _steps(dst) >= _steps(src):
            continue
        dst.mkdir(parents=True, exist_ok=True)
        for name in _SNAPSHOT_DIRS:
            if (src / name).is_dir():
                tmp = dst / f".{name}.restoring"
                shutil.rmtree(tmp, ignore_errors=True)
                shutil.copytree(src / name, tmp)
                shutil.rmtree(dst / name, ignore_errors=True)
                tmp.rename(dst / name)
        for f in src.iterdir():
            if f.is_file():
                shutil.copy2(f, dst / f.name)


def _steps(run_dir: Path) -> int:
    rd = RunDir(run_dir)
    if rd.marker.is_file():
        return sys.maxsize
    if not rd.has_checkpoint():
        return -1
    return int(rd.read_meta()["extra"]["counters"]["env_steps"])


__all__ = ["OnFinished", "install_snapshot", "run_trials", "train_unit", "unit_spec"]

"""`train(cfg) -> TrainResult` and `train_group(cfgs) -> [TrainResult]`: training runs on
the maze (``cfg.learner``: Recovery RL by default, SAC-Lagrangian or plain SAC; only Recovery
RL pre-trains). A run is a group of one: `train` is `train_group` of one seed, through the
same learner actor, driver and checkpoint code.

A group is S runs that differ only in their seed (and run directory). Each keeps everything
of a lone run: its own rollout actor(s), replays, RNG streams, counters, metrics, recording
and checkpoint, in exactly the run directory format, so evaluation, resume and the report
cannot tell a grouped seed from a lone one (a seed trained in a group may be resumed alone,
and the reverse). What they share is the learner process: a `learner.actor.LearnerActor`
holds the S agents with their parameters stacked, and one update runs every seed's update as
one batched matrix product per layer; SAC-Lagrangian seeds too.

Order of work: every value and file is checked first (`TrainConfig.validate`,
`training.run.prepare`), before Ray, torch or MuJoCo start; then the Ray session
(`ray_session`) or, with ``cfg.ray`` off, everything in this process; offline data is
collected when pre-training needs it (``pretrain_data`` auto); the learner pre-trains the
safety critic and recovery policy; then the rollout actors and the learner run the driver loop
(`training.driver.run_lanes`, one `Driver` per seed) until ``env_steps``; a checkpoint
(`RunDir.save_checkpoint`) ends each run, also when it is interrupted (Ctrl-C / SIGTERM), and
``resume`` continues it exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from training.config import TrainConfig
from training.driver import Driver, run_lanes
from training.run import Plan, SeedRun, TrainResult, prepare
from training.session import RaySession, ray_session

__all__ = ["Plan", "TrainResult", "check_group", "prepare", "train", "train_group"]


def learner_threads(cfg: TrainConfig, cpus: float) -> int:
    """The learner's torch threads: as configured, else every CPU of the run, at most 4.

    The rollout actors wait on the learner most of the time (an actor's env step costs about
    1.6 ms, its act 0.2 ms), so the learner gets their CPUs too. Measured on 2 cores (AMD
    EPYC), one seed and one actor, `passive-rl train --env-steps 5000 --pretrain-data none
    --learner-threads N`, twice in alternated order: 102.7 and 104.6 env steps/s on 2
    threads, 74.5 and 75.2 on 1 (the same episodes, bit for bit); a group of 5 seeds,
    `passive-rl bench train`: 204.5 seed-env-steps/s on 2 threads, 152.1 on 1. (An earlier
    measurement had one seed slower on 2 threads, 57 against 65 updates/s; it no longer
    holds.)
    """
    return cfg.learner_threads or max(1, min(int(cpus), 4))


def train(cfg: TrainConfig, *, driver_cls: type[Driver] = Driver) -> TrainResult:
    """Run (or continue) the training run `cfg` to its ``env_steps``: a group of one (see the
    module docstring). `driver_cls` replaces the per-seed driver class (tests inject faults
    with it)."""
    return train_group([cfg], driver_cls=driver_cls)[0]


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_loops(runs: list[Any], loop: Any) -> tuple[bool, float]:
    """Run `loop()` with every run's metrics file open, then checkpoint every run (also when
    interrupted by Ctrl-C or SIGTERM). Returns (interrupted, wall seconds)."""
    interrupted = False
    t0 = time.perf_counter()
    # SIGTERM (docker stop, a cluster's preemption) stops the run like Ctrl-C does: the
    # driver checkpoints what it has, and resume continues from there.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
    try:
        with contextlib.ExitStack() as files:
            for r in runs:
                r.driver.metrics_file = files.enter_context(
                    open(r.plan.run_dir.metrics, "a", encoding="utf-8")
                )
                if r.cfg.tensorboard:
                    from training.tensorboard import TensorBoardLog

                    # A resumed run drops the events an earlier session wrote after the
                    # checkpoint it continues (those at its env step came before it).
                    purge = r.driver.env_steps + 1 if r.plan.resume is not None else None
                    r.driver.tensorboard = files.enter_context(
                        TensorBoardLog(r.plan.run_dir.tensorboard, purge_step=purge)
                    )
            try:
                loop()
            except KeyboardInterrupt:
                interrupted = True
            for r in runs:
                r.driver.bar.close()
            wall = time.perf_counter() - t0
            for r in runs:
                r.driver.checkpoint()
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return interrupted, wall


def check_group(cfgs: Sequence[TrainConfig]) -> None:
    """ValueError unless the configs are seeds of one setup, each with its own directory."""
    if not cfgs:
        raise ValueError("a group needs at least one training config")
    ref = cfgs[0]
    for c in cfgs[1:]:
        diff = [
            f.name
            for f in dataclasses.fields(TrainConfig)
            if f.name not in ("seed", "out", "resume")
            and getattr(c, f.name) != getattr(ref, f.name)
        ]
        if diff:
            raise ValueError(
                f"the runs of a group differ only in seed and directory, not in {diff}"
            )
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the seeds of a group must differ: {seeds}")
    if any(c.out is None and c.resume is None for c in cfgs):
        return  # default directories differ by seed
    dirs = [c.out or c.resume for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise ValueError(f"the runs of a group need their own directories: {dirs}")


#: Times a run starts its learner again from the last checkpoint after the learner's process
#: died (its node was lost, it was killed), before it gives up.
LEARNER_RESTARTS = 3


class LearnerDied(RuntimeError):
    """The learner's process died; the run continues from its last checkpoint."""


def train_group(
    cfgs: Sequence[TrainConfig],
    *,
    rollout_cpus: float | None = None,
    driver_cls: type[Driver] = Driver,
    on_checkpoint: Callable[[int], None] | None = None,
    learner_restarts: int = LEARNER_RESTARTS,
) -> list[TrainResult]:
    """Train (or continue) S seeds of one setup with one group learner; see the module
    docstring. rollout_cpus: Ray CPUs of each rollout actor (default: the CPUs left by the
    learner, shared by all S x actors); on_checkpoint: called with a seed's index after each
    checkpoint of that seed. A learner that dies is started again, with fresh rollout actors,
    from every seed's last checkpoint (the exact resume), up to `learner_restarts` times;
    then `LearnerDied` names the checkpoints and the command that resumes them. Returns each
    seed's `TrainResult`, in order."""
    check_group(cfgs)
    plans = [prepare(c) for c in cfgs]  # every check before Ray, torch or MuJoCo start
    resumed = {p.resume is not None for p in plans}
    if len(resumed) > 1:
        raise ValueError("a group resumes all its runs or none (resume the others alone)")
    if True in resumed:
        steps = {int(p.resume.counters["env_steps"]) for p in plans}  # type: ignore[union-attr]
        if len(steps) > 1:
            raise ValueError(
                f"the runs of a group must have the same env steps to resume together: {steps}"
            )
    use_ray = cfgs[0].ray
    session: Any = ray_session() if use_ray else contextlib.nullcontext(RaySession(False, 1, 0))
    with session as ray_info:
        for restart in range(learner_restarts + 1):
            try:
                return _train_session(plans, ray_info, driver_cls, rollout_cpus, on_checkpoint)
            except LearnerDied as e:
                if restart == learner_restarts:
                    raise LearnerDied(_gave_up(plans, learner_restarts, e)) from e
                print(
                    f"the learner died ({e}); starting it again from the last checkpoint "
                    f"(restart {restart + 1} of at most {learner_restarts})",
                    file=sys.stderr,
                )
                plans = [_continue(p) for p in plans]
    raise AssertionError("unreachable")


def _continue(plan: Plan) -> Plan:
    """The plan that continues `plan`'s run from its last checkpoint, or starts it again when
    it has none yet (the rows of the lost start are removed)."""
    run_dir = plan.run_dir
    cfg = plan.cfg.replace(out=str(run_dir.path))
    if run_dir.has_checkpoint():
        # A resumed run was pre-trained when it started.
        return prepare(cfg.replace(resume=str(run_dir.path), pretrain_data=None))
    run_dir.metrics.unlink(missing_ok=True)
    return prepare(cfg.replace(resume=None))


def _gave_up(plans: list[Plan], restarts: int, err: BaseException) -> str:
    dirs = [str(p.run_dir.path) for p in plans]
    resume = " ".join(f"--resume {d}" for d in dirs[:1])
    where = ", ".join(str(p.run_dir.checkpoint) for p in plans if p.run_dir.has_checkpoint())
    return (
        f"the learner died {restarts + 1} times (last: {err}); the last checkpoint: "
        f"{where or 'none'}; continue with passive-rl train {resume} (each seed alone)"
    )


def _learner_died(backend: Any, err: BaseException, learner: Any) -> bool:
    """Whether `err`, escaping the loop, says the learner's process is gone (the rollout
    actors' failures are handled inside the loop)."""
    if not isinstance(err, backend.actor_errors):
        return False
    dead = getattr(err, "actor_id", None)
    own = getattr(getattr(learner, "_actor_id", None), "hex", lambda: None)()
    return dead is None or own is None or dead == own


def _train_session(
    plans: list[Plan],
    ray_info: RaySession,
    driver_cls: type[Driver],
    rollout_cpus: float | None,
    on_checkpoint: Callable[[int], None] | None,
) -> list[TrainResult]:
    """One learner and its rollout actors running the seeds of `plans` to their env steps
    (pre-training first, for a fresh run). `LearnerDied` when the learner's process dies."""
    from training.backend import InProcessBackend, LaneBackend, LaneHandle, RayBackend

    cfgs = [p.cfg for p in plans]
    use_ray = cfgs[0].ray
    backend = LaneBackend(RayBackend() if use_ray else InProcessBackend())
    runs = [SeedRun(p, ray_info, driver_cls, backend=backend) for p in plans]
    if on_checkpoint is not None:
        for i, r in enumerate(runs):
            r.on_checkpoint = functools.partial(on_checkpoint, i)
    n_actors = sum(c.actors for c in cfgs)
    cpus = ray_info.cpus
    share = rollout_cpus or max(0.01, min(1.0, (cpus - 1) / n_actors))
    learner: Any = None
    failed = False
    try:
        runs[0].check_resources(cfgs[0].actors)  # per seed: at most one actor per CPU
        records = runs[0].offline_records()
        for r in runs[1:]:  # one config: every seed pre-trains on the same records
            r.plan.run_dir.path.mkdir(parents=True, exist_ok=True)
        agent_cfgs = [r.agent_config() for r in runs]
        threads = learner_threads(cfgs[0], cpus)
        learner = backend.base.learner(
            [c.to_dict() for c in agent_cfgs],
            min(1, max(0, cpus - n_actors * share)),
            1 if ray_info.gpus else 0,
            threads,
        )
        precision = backend.get(backend.base.call(learner, "precision"))
        runs[0].log(f"learner precision: {describe_precision(precision)}")
        for i, (r, c) in enumerate(zip(runs, agent_cfgs, strict=True)):
            r.learner = LaneHandle(learner, i)
            r.restore(r.learner, c)
            r.precision_meta = precision
        if records is not None:
            _pretrain(backend, learner, runs, records, cfgs[0].pretrain_updates)
        for r, c in zip(runs, agent_cfgs, strict=True):
            r.build(r.learner, c, rollout_cpus=share)
        lanes = [r.driver for r in runs]
        interrupted, wall = run_loops(runs, lambda: run_lanes(backend, learner, lanes))
        return [r.result(interrupted, wall) for r in runs]
    except Exception as e:
        failed = True
        if learner is not None and _learner_died(backend, e, learner):
            raise LearnerDied(f"{type(e).__name__}") from e
        raise
    finally:
        for r in runs:
            # Kill what a failed session leaves (a restart needs its CPUs), and what runs on a
            # Ray that is not ours.
            r.close(kill=failed or not ray_info.started)
        if use_ray and learner is not None:
            with contextlib.suppress(Exception):
                backend.base.kill(learner)


def describe_precision(choice: dict[str, Any]) -> str:
    """One line of what a `learner.precision.PrecisionChoice` dict resolved to, and why."""
    line = f"{choice['precision']} on {choice['device']} (asked {choice['requested']}"
    line += f"; bf16 units: {choice['bf16_hardware']}"
    if choice.get("probe_speedup") is not None:
        line += f"; a hidden-layer product ran {choice['probe_speedup']:.2f}x faster in bf16"
    return line + ")"


def _pretrain(
    backend: Any, learner: Any, runs: list[SeedRun], records: dict[str, Any], updates: int
) -> None:
    """Every seed's safety critic and recovery policy pre-trained on the offline records, which
    then join the learner's replays as the config keeps them."""
    t = time.perf_counter()
    if not runs[0].cfg.pretrains:
        # Plain SAC and SAC-Lagrangian have no safety critic to pre-train: the data only seed
        # their replays (SAC-Lagrangian's cost replay too, where the config keeps it).
        per_seed = [{"risk_loss": math.nan} for _ in runs]
    else:
        per_seed = backend.get(backend.base.call(learner, "pretrain", records["records"], updates))
    backend.get(backend.base.call(learner, "add_offline", *runs[0].offline_records_kept(records)))
    for r, m in zip(runs, per_seed, strict=True):
        r.pretrain_meta = r.pretrain_record(records, m, time.perf_counter() - t)

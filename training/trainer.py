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
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from training.config import TrainConfig
from training.driver import Driver, run_lanes
from training.run import Plan, SeedRun, TrainResult, prepare
from training.session import RaySession, ray_session

__all__ = ["Plan", "TrainResult", "check_group", "prepare", "train", "train_group"]


def learner_threads(cfg: TrainConfig, cpus: float, actor_cpus: float, seeds: int = 1) -> int:
    """The learner's torch threads: as configured, else, for one seed, the CPUs the rollout
    actors leave, and for a group of seeds every CPU of the run; at most 4.

    Measured on 2 cores (AMD EPYC): a learner of one seed in a Ray worker ran slower on 2
    threads than on 1 (57 against 65 updates/s at batch 256; its 2-D products are too small
    to share well), while a group of 3 seeds trained end to end 1.3 times as fast on 2
    threads as on 1 (64 against 49 seed-env-steps/s): its batched products split across
    threads, and the rollout actors, which wait on the learner, use a fifth of a core.
    """
    usable = cpus if seeds > 1 else cpus - actor_cpus
    return cfg.learner_threads or max(1, min(int(usable), 4))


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


def train_group(
    cfgs: Sequence[TrainConfig],
    *,
    rollout_cpus: float | None = None,
    driver_cls: type[Driver] = Driver,
    on_checkpoint: Callable[[int], None] | None = None,
) -> list[TrainResult]:
    """Train (or continue) S seeds of one setup with one group learner; see the module
    docstring. rollout_cpus: Ray CPUs of each rollout actor (default: the CPUs left by the
    learner, shared by all S x actors); on_checkpoint: called with a seed's index after each
    checkpoint of that seed. Returns each seed's `TrainResult`, in order."""
    from training.backend import InProcessBackend, LaneBackend, LaneHandle, RayBackend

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
        backend = LaneBackend(RayBackend() if use_ray else InProcessBackend())
        runs = [SeedRun(p, ray_info, driver_cls, backend=backend) for p in plans]
        if on_checkpoint is not None:
            for i, r in enumerate(runs):
                r.on_checkpoint = functools.partial(on_checkpoint, i)
        n_actors = sum(c.actors for c in cfgs)
        cpus = ray_info.cpus
        share = rollout_cpus or max(0.01, min(1.0, (cpus - 1) / n_actors))
        learner: Any = None
        try:
            runs[0].check_resources(cfgs[0].actors)  # per seed: at most one actor per CPU
            records = runs[0].offline_records()
            for r in runs[1:]:  # one config: every seed pre-trains on the same records
                r.plan.run_dir.path.mkdir(parents=True, exist_ok=True)
            agent_cfgs = [r.agent_config() for r in runs]
            threads = learner_threads(cfgs[0], cpus, n_actors * share, len(cfgs))
            learner = backend.base.learner(
                [c.to_dict() for c in agent_cfgs],
                min(1, max(0, cpus - n_actors * share)),
                1 if ray_info.gpus else 0,
                threads,
            )
            for i, (r, c) in enumerate(zip(runs, agent_cfgs, strict=True)):
                r.learner = LaneHandle(learner, i)
                r.restore(r.learner, c)
            if records is not None:
                t = time.perf_counter()
                n = cfgs[0].pretrain_updates
                per_seed = backend.get(
                    backend.base.call(learner, "pretrain", records["records"], n)
                )
                backend.get(
                    backend.base.call(
                        learner, "add_offline", *runs[0].offline_records_kept(records)
                    )
                )
                for r, m in zip(runs, per_seed, strict=True):
                    r.pretrain_meta = r.pretrain_record(records, m, time.perf_counter() - t)
            for r, c in zip(runs, agent_cfgs, strict=True):
                r.build(r.learner, c, rollout_cpus=share)
            lanes = [r.driver for r in runs]
            interrupted, wall = run_loops(runs, lambda: run_lanes(backend, learner, lanes))
            return [r.result(interrupted, wall) for r in runs]
        finally:
            for r in runs:
                r.close()
            if use_ray and not ray_info.started and learner is not None:
                with contextlib.suppress(Exception):
                    backend.base.kill(learner)

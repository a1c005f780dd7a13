"""Running a sweep's trials on Ray: `run_trials` takes the trials to run and reports each one
as it finishes; nothing else of the sweep depends on how they are scheduled.

Seeds of one learner and config are grouped into one learner (`learner_units`). Each learner
is ONE Ray task (`run_trial`, or `run_group` for a group) inside its own placement group of
``actors + 1`` one-CPU bundles (on a cluster with GPUs: one bundle of ``actors + 1`` CPUs and a
GPU, for the GPU learner) that captures its rollout actors and learner, so a trial never
competes with another for its CPUs. At most ``floor(CPUs / (actors + 1))`` learners run at once
(no more than GPUs where there are; ``max_parallel`` lowers it); the others queue.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

from training.sweep_config import SweepConfig
from training.sweep_plan import Trial, learner_units, run_group, run_trial

#: Called once per finished trial with the trial (its `record` set when it succeeded), the
#: error (None on success) and the seconds since its learner started.
OnFinished = Callable[[Trial, str | None, float], None]


def run_trials(
    sc: SweepConfig, todo: list[Trial], on_finished: OnFinished
) -> list[tuple[Trial, str]]:
    """Run the `todo` trials with `sc`'s resources (``actors_per_trial``, ``max_parallel``,
    ``seeds_per_learner``); returns the failed trials with their errors. A failed learner does
    not stop the others. ValueError when one trial does not fit the cluster."""
    from training.session import ray_session

    with ray_session() as session:
        cpus, gpus = session.cpus, session.gpus
        per_trial = sc.actors_per_trial + 1
        parallel = _parallel_learners(sc, per_trial, cpus, gpus)
        bundles = _bundles(per_trial, gpus)
        units = learner_units(todo, sc.seeds_per_learner)
        print(
            f"sweep: {cpus} CPUs, {gpus} GPUs, {per_trial} CPUs per learner, at most "
            f"{parallel} learners at once; {len(todo)} trials in {len(units)} learners "
            f"(up to {sc.seeds_per_learner} seeds each)",
            file=sys.stderr,
        )
        return _run_units(units, bundles, parallel, on_finished)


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
    """The placement group bundles of one learner (ValueError when no node can hold the one
    bundle of a GPU learner)."""
    if not gpus:
        return [{"CPU": 1}] * per_trial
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
    return [{"CPU": per_trial, "GPU": 1}]


def _run_units(
    units: list[list[Trial]],
    bundles: list[dict[str, float]],
    parallel: int,
    on_finished: OnFinished,
) -> list[tuple[Trial, str]]:
    """Keep up to `parallel` learners running until every unit has finished."""
    import ray
    from ray.util.placement_group import placement_group

    solo = ray.remote(num_cpus=0, max_retries=0)(run_trial)
    grouped = ray.remote(num_cpus=0, max_retries=0)(run_group)
    failures: list[tuple[Trial, str]] = []
    queue = list(units)
    inflight: dict[Any, tuple[list[Trial], Any, float]] = {}
    while queue or inflight:
        while queue and len(inflight) < parallel:
            unit = queue.pop(0)
            pg = placement_group(bundles, strategy="PACK")
            ref = _submit(unit, pg, solo, grouped)
            inflight[ref] = (unit, pg, time.perf_counter())
        ready, _ = ray.wait(list(inflight), num_returns=1)
        for ref in ready:
            unit, pg, t0 = inflight.pop(ref)
            failures += _collect(ref, unit, pg, t0, on_finished)
    return failures


def _submit(unit: list[Trial], pg: Any, solo: Any, grouped: Any) -> Any:
    """Start one learner's task in placement group `pg`; returns its object reference."""
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    strategy = PlacementGroupSchedulingStrategy(pg, placement_group_capture_child_tasks=True)
    if len(unit) == 1:
        t = unit[0]
        return solo.options(scheduling_strategy=strategy).remote(t.cfg, t.config, t.seed, t.params)
    # The group's rollout actors share the trial's actor CPUs.
    share = 1.0 / len(unit)
    return grouped.options(scheduling_strategy=strategy).remote(
        [t.cfg for t in unit],
        [(t.config, t.seed) for t in unit],
        unit[0].params,
        share,
    )


def _collect(
    ref: Any, unit: list[Trial], pg: Any, t0: float, on_finished: OnFinished
) -> list[tuple[Trial, str]]:
    """The records of a finished learner into its trials, its placement group removed, each
    trial reported; returns the trials that failed with their errors."""
    import ray
    from ray.util.placement_group import remove_placement_group

    errors: list[str | None]
    try:
        out = ray.get(ref)
        records = [out] if len(unit) == 1 else out
        for t, rec in zip(unit, records, strict=True):
            t.record = rec
        errors = [None] * len(unit)
    except Exception as e:  # a failed learner does not stop the others
        errors = [f"{type(e).__name__}: {e}"] * len(unit)
    finally:
        remove_placement_group(pg)
    for t, err in zip(unit, errors, strict=True):
        on_finished(t, err, time.perf_counter() - t0)
    return [(t, err) for t, err in zip(unit, errors, strict=True) if err is not None]

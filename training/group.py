"""Several seeds of one training setup in one learner: `train_group(cfgs) -> [TrainResult]`.

A group is S runs that differ only in their seed (and run directory). Each keeps everything
of a lone run: its own rollout actor(s), replays, RNG streams, counters, metrics, recording
and checkpoint, in exactly the run directory format of `train`, so evaluation, resume and the
report cannot tell a grouped seed from a lone one (a seed trained in a group may be resumed
alone, and the reverse). What they share is the learner process: a `GroupLearner` holds the
S agents with their parameters stacked (`learner.MultiSeedAgent`), and one update runs every
seed's update as one batched matrix product per layer: the same code path as a lone agent,
whose learner is the one-seed case of the same stacked update. SAC-Lagrangian seeds
(``learner="sac-lag"``) group too, in a `learner.lagrangian.LagrangianGroup`: one process, each
seed updated after the other exactly as alone (sac-lag has no stacked update to share).

The driver (`GroupDriver`) runs one `training.driver.Driver` per seed (its lane) and replaces
only their training step: a chunk of updates goes to the group when every lane owes it, so
the samples-per-insert rule holds for every seed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from training.config import TrainConfig
from training.driver import Driver
from training.trainer import TrainResult, _Run, learner_threads, prepare, run_loops


class GroupLearner:
    """The learner of a group: S agents of one config (stacked), each seed's replays, RNG
    stream and counters. Every per-seed method takes the seed's lane index first and returns
    what `learner.actor.LearnerActor` returns for a lone run."""

    def __init__(
        self,
        agent_configs: Sequence[Any],
        device: str | None = None,
        num_threads: int | None = None,
    ) -> None:
        import torch

        from learner import AgentConfig
        from learner.actor import _pick_device
        from learner.lagrangian import LagrangianGroup
        from learner.multi import MultiSeedAgent
        from learner.replay import make_replays

        cfgs = [
            c if isinstance(c, AgentConfig) else AgentConfig.from_dict(dict(c))
            for c in agent_configs
        ]
        dev = _pick_device(device)
        cfgs = [dataclasses.replace(c, device=dev) for c in cfgs]
        if num_threads is not None:
            torch.set_num_threads(max(1, int(num_threads)))
        self.configs = cfgs
        # sac-lag has no stacked update: its seeds are updated one after another.
        self.lagrangian = cfgs[0].algorithm == "sac-lag"
        self.agent: Any = LagrangianGroup(cfgs) if self.lagrangian else MultiSeedAgent(cfgs)
        self.replays = [make_replays(c) for c in cfgs]
        # The stream a lone learner of this seed draws its batches from (LearnerActor's).
        self.rngs = [
            np.random.default_rng(np.random.SeedSequence(c.seed, spawn_key=(1,))) for c in cfgs
        ]
        self.env_steps = [0] * len(cfgs)
        self.fragments = [0] * len(cfgs)

    @property
    def size(self) -> int:
        return len(self.configs)

    def add_fragment(self, i: int, fragment: Mapping[str, Any]) -> int:
        task, risk = fragment["task"], fragment["risk"]
        if len(task["obs"]) != len(risk["obs"]):
            raise ValueError(
                f"fragment has {len(task['obs'])} task but {len(risk['obs'])} risk records"
            )
        if self.lagrangian and "episode_costs" not in fragment:
            raise ValueError("sac-lag: the fragment lacks the episode costs of its episodes")
        self.replays[i][0].add_batch(task)
        self.replays[i][1].add_batch(risk)
        if self.lagrangian:
            self.agent.agent(i).observe_episode_costs(fragment["episode_costs"])
        self.env_steps[i] += len(task["obs"])
        self.fragments[i] += 1
        return self.env_steps[i]

    def train(self, n_updates: int) -> list[dict[str, float]]:
        """n_updates updates of every seed, each on batches from its own replays; per seed
        the mean metrics of the chunk plus its counters."""
        n = int(n_updates)
        if n < 0:
            raise ValueError(f"n_updates={n_updates!r} must be >= 0")
        if n and any(len(task) == 0 for task, _ in self.replays):
            raise ValueError("cannot train: a seed's replay is empty (add fragments first)")
        tasks = [task for task, _ in self.replays]
        # Plain SAC never consults the safety critic, so it is not trained; sac-lag trains
        # its cost critics on the cost replay.
        trains_risk = self.configs[0].use_recovery or self.lagrangian
        risks = [risk for _, risk in self.replays] if trains_risk else None
        per_seed = (
            self.agent.train_on(tasks, risks, n, None, self.rngs)
            if n
            else [{} for _ in self.configs]
        )
        return [{**m, **self.counters(i)} for i, m in enumerate(per_seed)]

    def pretrain(
        self, risk_data: Mapping[str, np.ndarray], n_updates: int, batch_size: int | None = None
    ) -> list[dict[str, float]]:
        """Every seed pre-trains its safety critic and recovery policy on the same offline
        records (each with its own RNG stream); per seed the last chunk's mean metrics."""
        from learner.replay import RiskReplay

        n = len(np.asarray(risk_data["obs"]))
        if n == 0:
            raise ValueError("pretrain: the risk dataset is empty")
        cfg = self.configs[0]
        buf = RiskReplay(cfg.obs_dim, cfg.act_dim, n, cfg.violation_fraction)
        buf.add_batch({k: risk_data[k] for k in ("obs", "action", "cost", "next_obs", "done")})
        per_seed = self.agent.train_on(
            None, [buf] * self.size, int(n_updates), batch_size, self.rngs
        )
        return [{**m, **self.counters(i)} for i, m in enumerate(per_seed)]

    def add_offline(
        self,
        task_data: Mapping[str, np.ndarray] | None = None,
        risk_data: Mapping[str, np.ndarray] | None = None,
    ) -> list[dict[str, Any]]:
        """Every seed keeps the same offline records in its online replays (see
        ``LearnerActor.add_offline``)."""
        for task_replay, risk_replay in self.replays:
            if task_data is not None:
                task_replay.add_batch(task_data)
            if risk_data is not None:
                risk_replay.add_batch(risk_data)
        return [self.counters(i) for i in range(self.size)]

    def get_weights(self, i: int) -> tuple[int, dict[str, np.ndarray]]:
        return self.agent.agent(i).version, self.agent.get_weights(i)

    def counters(self, i: int) -> dict[str, Any]:
        a = self.agent.agent(i)
        task, risk = self.replays[i]
        out: dict[str, Any] = {
            "updates": a.updates,
            "risk_updates": a.risk_updates,
            "version": a.version,
            "env_steps": self.env_steps[i],
            "fragments": self.fragments[i],
            "task_replay_size": len(task),
            "risk_replay_size": len(risk),
        }
        if self.lagrangian:
            out.update(a.lagrange_info())  # as `LearnerActor.counters` for a lone sac-lag run
        return out

    def state(self, i: int) -> dict[str, Any]:
        """Seed i's state in exactly the format of `LearnerActor.state()`."""
        task, risk = self.replays[i]
        return {
            "agent": {k: v.detach().cpu() for k, v in self.agent.state_dict(i).items()},
            "task_replay": task.state_dict(),
            "risk_replay": risk.state_dict(),
            "counters": self.counters(i),
            "config": self.configs[i].to_dict(),
        }

    def load_state(
        self,
        i: int,
        agent_state: Mapping[str, Any] | None = None,
        task_replay: Mapping[str, np.ndarray] | None = None,
        risk_replay: Mapping[str, np.ndarray] | None = None,
        env_steps: int | None = None,
    ) -> dict[str, int]:
        if agent_state is not None:
            self.agent.load_state_dict(i, agent_state)
        if task_replay is not None:
            self.replays[i][0].load_state_dict(task_replay)
        if risk_replay is not None:
            self.replays[i][1].load_state_dict(risk_replay)
        if env_steps is not None:
            self.env_steps[i] = int(env_steps)
        return self.counters(i)


class RemoteGroupLearner(GroupLearner):
    """GroupLearner as a Ray actor: publishes each seed's weights once per version."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._published: list[tuple[int, Any] | None] = [None] * self.size

    def publish(self, i: int) -> tuple[int, Any]:
        import ray

        version = self.agent.agent(i).version
        held = self._published[i]
        if held is None or held[0] != version:
            self._published[i] = held = (version, ray.put(self.agent.get_weights(i)))
        return held


@dataclass(frozen=True)
class LaneHandle:
    """One seed (lane) of a group learner, where a lone run has its learner actor."""

    learner: Any
    lane: int


class GroupBackend:
    """A backend (`training.backend`) whose learner handles are lanes of a group learner."""

    def __init__(self, base: Any, ray: bool) -> None:
        self.base = base
        self.ray = ray
        self.actor_errors = base.actor_errors
        self.task_error = base.task_error

    def call(self, handle: Any, method: str, *args: Any) -> Any:
        if isinstance(handle, LaneHandle):
            return self.base.call(handle.learner, method, handle.lane, *args)
        return self.base.call(handle, method, *args)

    def get(self, ref: Any, timeout: float | None = None) -> Any:
        return self.base.get(ref, timeout)

    def wait(self, refs: list[Any], timeout: float | None) -> list[Any]:
        return self.base.wait(refs, timeout)

    def publish(self, handle: LaneHandle) -> tuple[int, Any]:
        method = "publish" if self.ray else "get_weights"
        return self.base.get(self.base.call(handle.learner, method, handle.lane))

    def feed(self, handle: LaneHandle, fragment_ref: Any) -> None:
        # On Ray the reference goes on as it is: the learner fetches the data itself.
        data = fragment_ref if self.ray else self.base.get(fragment_ref)
        self.base.call(handle.learner, "add_fragment", handle.lane, data)

    def rollout_actor(self, num_cpus: float, *args: Any, **kwargs: Any) -> Any:
        return self.base.rollout_actor(num_cpus, *args, **kwargs)

    def kill(self, handle: Any) -> None:
        if not isinstance(handle, LaneHandle):
            self.base.kill(handle)


class GroupDriver:
    """Runs every lane's `Driver` with one training step for the whole group."""

    def __init__(self, backend: GroupBackend, learner: Any, lanes: list[Driver]) -> None:
        self.backend = backend
        self.learner = learner
        self.lanes = lanes
        self.train_ref: Any = None

    def _submit_train(self) -> None:
        if self.train_ref is not None:
            return
        # Every lane owes at least k updates: no seed gets ahead of its own ratio.
        k = min(d.rule.next_chunk(d.env_steps, d.updates) for d in self.lanes)
        if k > 0:
            self.train_ref = self.backend.base.call(self.learner, "train", k)
            for d in self.lanes:
                d.train_inflight = k

    def loop(self) -> None:
        while True:
            for d in self.lanes:
                d._submit_collects()
            self._submit_train()
            owner: dict[Any, Driver | None] = {r: d for d in self.lanes for r in d.pending}
            if self.train_ref is not None:
                owner[self.train_ref] = None
            if not owner:
                if all(d.done for d in self.lanes):
                    break
                if any(all(a is None for a in d.actors) for d in self.lanes):
                    raise RuntimeError("a seed of the group has no rollout actor left")
                continue
            ready = self.backend.wait(list(owner), timeout=1.0)
            for ref in ready:
                lane = owner[ref]
                if lane is None:
                    results = self.backend.get(ref)
                    self.train_ref = None
                    for d, metrics in zip(self.lanes, results, strict=True):
                        d.after_train(metrics)
                else:
                    lane._dispatch(ref)
        # Every seed's final evaluation at once, each on its own rollout actor.
        for d in self.lanes:
            d.submit_final_evaluation()
        for d in self.lanes:
            d.finish_evaluations()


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
) -> list[TrainResult]:
    """Train (or continue) S seeds of one setup with one group learner; see the module
    docstring. rollout_cpus: Ray CPUs of each rollout actor (default: the CPUs left by the
    learner, shared by all S x actors). Returns each seed's `TrainResult`, in order."""
    import contextlib

    from training.backend import InProcessBackend, RayBackend
    from training.session import RaySession, ray_session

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
        backend = GroupBackend(RayBackend() if use_ray else InProcessBackend(), use_ray)
        runs = [_Run(p, ray_info, driver_cls, backend=backend) for p in plans]
        n_actors = sum(c.actors for c in cfgs)
        cpus = ray_info.cpus
        share = rollout_cpus or max(0.01, min(1.0, (cpus - 1) / n_actors))
        learner: Any = None
        try:
            runs[0].check_resources(n_actors * share)
            records = runs[0].offline_records()
            for r in runs[1:]:  # one config: every seed pre-trains on the same records
                r.plan.run_dir.path.mkdir(parents=True, exist_ok=True)
            agent_cfgs = [r._agent_config() for r in runs]
            threads = learner_threads(cfgs[0], cpus, n_actors * share, len(cfgs))
            if use_ray:
                import ray

                gpus = ray_info.gpus
                cls = ray.remote(
                    num_cpus=min(1, max(0, cpus - n_actors * share)), num_gpus=1 if gpus else 0
                )(RemoteGroupLearner)
                learner = cls.remote([c.to_dict() for c in agent_cfgs], None, threads)
            else:
                learner = GroupLearner(agent_cfgs)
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
            group = GroupDriver(backend, learner, [r.driver for r in runs])
            interrupted, wall = run_loops(runs, group.loop)
            return [r.result(interrupted, wall) for r in runs]
        finally:
            for r in runs:
                r.close()
            if use_ray and not ray_info.started and learner is not None:
                with contextlib.suppress(Exception):
                    backend.base.kill(learner)

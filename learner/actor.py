"""The learner as a Ray actor: S >= 1 seeds of one agent config, their replays, versioned
weight publishing.

This is the only module of ``learner/`` that imports Ray. `LearnerActor` is a plain class
(testable in process); `remote_learner_actor()` builds its Ray actor class. A lone training
run is a group of one: the same class, the same stacked update, the same formats.

The seeds stay independent: each has its own agent (parameters stacked with the others', so
one update runs every seed's matrix products as one batched product per layer), replays, RNG
stream and counters, and its update is exactly the one it would do alone. SAC-Lagrangian
seeds are a `learner.lagrangian.LagrangianGroup` (their PID multipliers are per seed).

Every per-seed method takes the seed's lane index first. Data in: `add_fragment(i, fragment)`
takes a rollout fragment (``fragment["task"]`` and ``fragment["risk"]`` records, as
`learner.split_transition` builds them). Data out: `publish(i)` returns ``(version,
ObjectRef)`` of seed i's acting weights, with one ``ray.put`` per version; rollout actors fetch
the object themselves, so the weights never pass through the driver. `state(i)` is everything
a checkpoint of seed i needs, as tensors and NumPy arrays (no pickle on disk).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import ray
import torch

from learner.config import AgentConfig
from learner.lagrangian import LagrangianGroup
from learner.multi import MultiSeedAgent
from learner.replay import RiskReplay, make_replays

#: Record fields of a risk (safety) dataset.
_RISK_FIELDS = ("obs", "action", "cost", "next_obs", "done")


def _pick_device(requested: str | None) -> str:
    """The requested device, else CUDA when Ray gave this worker a GPU, else CPU."""
    if requested:
        return requested
    try:
        gpus = ray.get_gpu_ids() if ray.is_initialized() else []
    except Exception:  # outside a Ray worker
        gpus = []
    return "cuda" if gpus and torch.cuda.is_available() else "cpu"


class LearnerActor:
    """S agents of one config (stacked), each seed's replays, RNG stream and counters.

    agent_configs: one AgentConfig (or its to_dict()) per seed, equal apart from the seed.
    device: None picks CUDA when Ray assigned a GPU to this actor, else CPU; a string
    overrides the configs' device. num_threads: torch threads of this process (None: as is).
    """

    def __init__(
        self,
        agent_configs: Sequence[AgentConfig | Mapping[str, Any]],
        device: str | None = None,
        num_threads: int | None = None,
    ) -> None:
        if isinstance(agent_configs, (AgentConfig, Mapping)):
            raise TypeError(
                "LearnerActor takes a list of agent configs, one per seed (got one config: "
                "pass [config] for a single seed)"
            )
        cfgs = [
            c if isinstance(c, AgentConfig) else AgentConfig.from_dict(dict(c))
            for c in agent_configs
        ]
        if not cfgs:
            raise ValueError("LearnerActor needs at least one agent config")
        dev = _pick_device(device)
        cfgs = [dataclasses.replace(c, device=dev) for c in cfgs]
        if num_threads is not None:
            torch.set_num_threads(max(1, int(num_threads)))
        self.configs = cfgs
        self.lagrangian = cfgs[0].algorithm == "sac-lag"
        self.agent: MultiSeedAgent | LagrangianGroup = (
            LagrangianGroup(cfgs) if self.lagrangian else MultiSeedAgent(cfgs)
        )
        # What `auto` resolved to here is what the checkpoints record, so that a resumed run
        # keeps its precision wherever it resumes.
        resolved = self.agent.precision.precision
        self.configs = [dataclasses.replace(c, precision=resolved) for c in cfgs]
        self.replays = [make_replays(c) for c in cfgs]
        # Each seed's batches come from its own stream, independent of the actors' streams.
        self.rngs = [
            np.random.default_rng(np.random.SeedSequence(c.seed, spawn_key=(1,))) for c in cfgs
        ]
        self.env_steps = [0] * len(cfgs)  # transitions added
        self.fragments = [0] * len(cfgs)
        self._published: list[tuple[int, Any] | None] = [None] * len(cfgs)

    @property
    def size(self) -> int:
        return len(self.configs)

    def precision(self) -> dict[str, Any]:
        """What the update runs in on this actor's device (`learner.precision`), as a dict."""
        return self.agent.precision.to_dict()

    # -- data in ---------------------------------------------------------------------------

    def add_fragment(self, i: int, fragment: Mapping[str, Any]) -> int:
        """Store a fragment's task and risk records for seed i; returns its transitions.

        sac-lag: the risk records carry one cost per constraint, and the fragment's
        ``"episode_costs"`` (one row per episode that ended in it) go to the PID rule.
        """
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

    def add_offline(
        self,
        task_data: Mapping[str, np.ndarray] | None = None,
        risk_data: Mapping[str, np.ndarray] | None = None,
    ) -> list[dict[str, Any]]:
        """Keep offline records in every seed's online replays (``--offline-replay``): task
        records (obs, action, reward, next_obs, done) in the task replay, risk records in the
        risk replay. They are saved with the replays, so a resumed run has them; they are not
        counted as env steps. Per seed its counters."""
        for task_replay, risk_replay in self.replays:
            if task_data is not None:
                task_replay.add_batch(task_data)
            if risk_data is not None:
                risk_replay.add_batch(risk_data)
        return [self.counters(i) for i in range(self.size)]

    # -- learning --------------------------------------------------------------------------

    def train(self, n_updates: int, batch_size: int | None = None) -> list[dict[str, float]]:
        """n_updates updates of every seed, each on fresh batches from its own replays; per
        seed the mean metrics of the chunk plus its counters, and ``update_ms``: the
        chunk's milliseconds per update, for all seeds together.

        The chunk runs without a host round trip per update: batches go from the replays
        straight into the learner, and the metrics are read once at the end.
        """
        n = int(n_updates)
        if n < 0:
            raise ValueError(f"n_updates={n_updates!r} must be >= 0")
        if n and any(len(task) == 0 for task, _ in self.replays):
            raise ValueError("cannot train: a seed's replay is empty (add fragments first)")
        tasks = [task for task, _ in self.replays]
        # Plain SAC (use_recovery off) never consults the safety critic, so it is not trained:
        # a third less work per update. sac-lag trains its cost critics on the cost replay.
        trains_risk = self.configs[0].use_recovery or self.lagrangian
        risks = [risk for _, risk in self.replays] if trains_risk else None
        t0 = time.perf_counter()
        per_seed = (
            self.agent.train_on(tasks, risks, n, batch_size, self.rngs)
            if n
            else [{} for _ in self.configs]
        )
        if n:
            # The whole learner's time per update (all seeds at once), measured in here: what
            # the update costs while actors share the machine, beside its rate alone.
            update_ms = 1e3 * (time.perf_counter() - t0) / n
            per_seed = [{**m, "update_ms": update_ms} for m in per_seed]
        return [{**m, **self.counters(i)} for i, m in enumerate(per_seed)]

    def pretrain(
        self, risk_data: Mapping[str, np.ndarray], n_updates: int, batch_size: int | None = None
    ) -> list[dict[str, float]]:
        """Pre-train every seed's safety critic and recovery policy on the same offline risk
        records (arrays obs, action (normalised), cost, next_obs, done; each seed with its own
        RNG stream). The records go into a buffer of their own, not the online replays, kept
        only for this call. Per seed the chunk's mean metrics plus its counters."""
        if self.lagrangian:
            raise ValueError(
                "sac-lag has no safety critic or recovery policy to pre-train on offline data"
            )
        n = len(np.asarray(risk_data["obs"]))
        if n == 0:
            raise ValueError("pretrain: the risk dataset is empty")
        cfg = self.configs[0]
        buf = RiskReplay(cfg.obs_dim, cfg.act_dim, n, cfg.violation_fraction)
        buf.add_batch({k: risk_data[k] for k in _RISK_FIELDS})
        per_seed = self.agent.train_on(
            None, [buf] * self.size, int(n_updates), batch_size, self.rngs
        )
        return [{**m, **self.counters(i)} for i, m in enumerate(per_seed)]

    # -- weights out -----------------------------------------------------------------------

    def publish(self, i: int) -> tuple[int, Any]:
        """(version, ObjectRef of seed i's acting weights); ray.put once per version."""
        version = self.agent.agent(i).version
        held = self._published[i]
        if held is None or held[0] != version:
            self._published[i] = held = (version, ray.put(self.agent.get_weights(i)))
        return held

    def get_weights(self, i: int) -> tuple[int, dict[str, np.ndarray]]:
        return self.agent.agent(i).version, self.agent.get_weights(i)

    # -- state -----------------------------------------------------------------------------

    def counters(self, i: int) -> dict[str, Any]:
        """Seed i's counters; for sac-lag also its multipliers now, ``lagrange_<constraint>``."""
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
            out.update(a.lagrange_info())
        return out

    def state(self, i: int) -> dict[str, Any]:
        """Seed i's agent (Agent.state_dict, tensors on CPU), task_replay / risk_replay
        (array dicts), counters, config (to_dict): the same for a seed of any group size."""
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
        agent_state: Mapping[str, torch.Tensor] | None = None,
        task_replay: Mapping[str, np.ndarray] | None = None,
        risk_replay: Mapping[str, np.ndarray] | None = None,
        env_steps: int | None = None,
    ) -> dict[str, int]:
        """Restore (parts of) seed i's state() for resuming; returns its counters."""
        if agent_state is not None:
            self.agent.load_state_dict(i, agent_state)
        if task_replay is not None:
            self.replays[i][0].load_state_dict(task_replay)
        if risk_replay is not None:
            self.replays[i][1].load_state_dict(risk_replay)
        if env_steps is not None:
            self.env_steps[i] = int(env_steps)
        self._published[i] = None
        return self.counters(i)


def remote_learner_actor(num_cpus: float = 1, num_gpus: float = 0) -> Any:
    """The Ray actor class of LearnerActor with the given resources."""
    return ray.remote(num_cpus=num_cpus, num_gpus=num_gpus)(LearnerActor)

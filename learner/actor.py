"""The learner as a Ray actor: the Agent, both replays, versioned weight publishing.

This is the only module of ``learner/`` that imports Ray. `LearnerActor` is a plain class
(testable in-process); `remote_learner_actor()` builds its Ray actor class.

Data in: `add_fragment` takes a rollout fragment (``fragment["task"]`` and ``fragment["risk"]``
records, as `learner.split_transition` builds them). Data out: `publish()` returns
``(version, ObjectRef)`` of the acting weights, with one ``ray.put`` per version; rollout
actors fetch the object themselves, so the weights never pass through the driver.
`state()` is everything a checkpoint needs, as tensors and NumPy arrays (no pickle on disk).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import ray
import torch

from learner.config import AgentConfig
from learner.lagrangian import make_agent
from learner.replay import RiskReplay, make_replays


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
    """Agent + task/risk replay; trains on request and publishes versioned weights.

    agent_config: AgentConfig or its to_dict(). device: None picks CUDA when Ray assigned a
    GPU to this actor, else CPU; a string overrides the config's device.
    """

    def __init__(
        self,
        agent_config: AgentConfig | Mapping[str, Any],
        device: str | None = None,
        num_threads: int | None = None,
    ) -> None:
        cfg = (
            agent_config
            if isinstance(agent_config, AgentConfig)
            else AgentConfig.from_dict(dict(agent_config))
        )
        cfg = dataclasses.replace(cfg, device=_pick_device(device))
        if num_threads is not None:
            torch.set_num_threads(max(1, int(num_threads)))
        self.config = cfg
        self.agent = make_agent(cfg)  # learner.Agent, or the sac-lag LagrangianAgent
        self.lagrangian = cfg.algorithm == "sac-lag"
        self.task_replay, self.risk_replay = make_replays(cfg)
        self.rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(1,)))
        self.env_steps = 0  # transitions added
        self.fragments = 0
        self._published: tuple[int, Any] | None = None

    # -- data in -----------------------------------------------------------------------

    def add_fragment(self, fragment: Mapping[str, Any]) -> int:
        """Store a fragment's task and risk records; returns the total transitions stored.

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
        self.task_replay.add_batch(task)
        self.risk_replay.add_batch(risk)
        if self.lagrangian:
            self.agent.observe_episode_costs(fragment["episode_costs"])
        self.env_steps += len(task["obs"])
        self.fragments += 1
        return self.env_steps

    # -- learning ----------------------------------------------------------------------

    def train(self, n_updates: int, batch_size: int | None = None) -> dict[str, float]:
        """n_updates full agent updates on fresh batches; returns mean metrics plus counters.

        The chunk runs without a host round trip per update: batches go from the replays
        straight into the learner, and the metrics are read once at the end.
        """
        n = int(n_updates)
        if n < 0:
            raise ValueError(f"n_updates={n_updates!r} must be >= 0")
        if n and len(self.task_replay) == 0:
            raise ValueError("cannot train: the replay is empty (add fragments first)")
        # Plain SAC (use_recovery off) never consults the safety critic, so it is not trained:
        # that is a third less work per update. sac-lag trains its cost critics on the risk
        # (cost) replay.
        risk = self.risk_replay if self.config.use_recovery or self.lagrangian else None
        out = self.agent.train_on(self.task_replay, risk, n, batch_size, self.rng) if n else {}
        out.update(self.counters())
        return out

    def pretrain(
        self, risk_data: Mapping[str, np.ndarray], n_updates: int, batch_size: int | None = None
    ) -> dict[str, float]:
        """Pre-train safety critic and recovery policy on an offline risk dataset.

        risk_data: arrays obs, action (normalised), cost, next_obs, done. It goes into its own
        buffer (not the online replay) and is kept only for this call.
        """
        n = len(np.asarray(risk_data["obs"]))
        if n == 0:
            raise ValueError("pretrain: the risk dataset is empty")
        buf = RiskReplay(
            self.config.obs_dim, self.config.act_dim, n, self.config.violation_fraction
        )
        buf.add_batch({k: risk_data[k] for k in ("obs", "action", "cost", "next_obs", "done")})
        metrics = self.agent.pretrain(buf, int(n_updates), batch_size, rng=self.rng)
        metrics.update(self.counters())
        return metrics

    def add_offline(
        self,
        task_data: Mapping[str, np.ndarray] | None = None,
        risk_data: Mapping[str, np.ndarray] | None = None,
    ) -> dict[str, Any]:
        """Keep offline records in the online replays (``--offline-replay``): task records
        (obs, action, reward, next_obs, done) in the task replay, risk records in the risk
        replay. They are saved with the replays, so a resumed run has them; they are not
        counted as env steps."""
        if task_data is not None:
            self.task_replay.add_batch(task_data)
        if risk_data is not None:
            self.risk_replay.add_batch(risk_data)
        return self.counters()

    # -- weights out -------------------------------------------------------------------

    def publish(self) -> tuple[int, Any]:
        """(version, ObjectRef of get_weights()); ray.put happens once per version."""
        version = self.agent.version
        if self._published is None or self._published[0] != version:
            self._published = (version, ray.put(self.agent.get_weights()))
        return self._published

    def get_weights(self) -> tuple[int, dict[str, np.ndarray]]:
        return self.agent.version, self.agent.get_weights()

    # -- state -------------------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        """Counters; for sac-lag also the multipliers now, ``lagrange_<constraint>``."""
        out: dict[str, Any] = {
            "updates": self.agent.updates,
            "risk_updates": self.agent.risk_updates,
            "version": self.agent.version,
            "env_steps": self.env_steps,
            "fragments": self.fragments,
            "task_replay_size": len(self.task_replay),
            "risk_replay_size": len(self.risk_replay),
        }
        if self.lagrangian:
            out.update(self.agent.lagrange_info())
        return out

    def state(self) -> dict[str, Any]:
        """agent (Agent.state_dict, tensors on CPU), task_replay / risk_replay (array dicts),
        counters, config (to_dict)."""
        return {
            "agent": {k: v.detach().cpu() for k, v in self.agent.state_dict().items()},
            "task_replay": self.task_replay.state_dict(),
            "risk_replay": self.risk_replay.state_dict(),
            "counters": self.counters(),
            "config": self.config.to_dict(),
        }

    def load_state(
        self,
        agent_state: Mapping[str, torch.Tensor] | None = None,
        task_replay: Mapping[str, np.ndarray] | None = None,
        risk_replay: Mapping[str, np.ndarray] | None = None,
        env_steps: int | None = None,
    ) -> dict[str, int]:
        """Restore (parts of) a state() for resuming; returns the counters."""
        if agent_state is not None:
            self.agent.load_state_dict(agent_state)
        if task_replay is not None:
            self.task_replay.load_state_dict(task_replay)
        if risk_replay is not None:
            self.risk_replay.load_state_dict(risk_replay)
        if env_steps is not None:
            self.env_steps = int(env_steps)
        self._published = None
        return self.counters()


def remote_learner_actor(num_cpus: float = 1, num_gpus: float = 0) -> Any:
    """The Ray actor class of LearnerActor with the given resources."""
    return ray.remote(num_cpus=num_cpus, num_gpus=num_gpus)(LearnerActor)

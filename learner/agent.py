"""Recovery RL agent: SAC task policy + safety critic + recovery policy (SAFE_RL.md).

Acting:   a_task ~ pi_task(s); if Q_risk(s_risk, a_task) > eps_risk execute pi_rec(s_risk).
          The recovery policy acts with its mode tanh(mean): recovery is the escape from a
          risky region, and exploration noise there only adds risk. It is trained on
          reparameterised samples, so its std still shrinks where Q_risk is sharp.
Learning: one `update` trains the SAC critics, actor and alpha on a task batch, then the
          safety critic and recovery policy on a risk batch.

The networks always take the full observation and pick and normalise their view of it: one
task view (policy and critics) and one risk view (safety critic and recovery policy) per
agent. Everything that crosses a process boundary (weights for rollout actors, state for
checkpoints) is a flat dict of arrays or tensors, never a pickle.

Training runs on `StackedLearner`, which updates S agents of one config at once (S = 1 for a
lone `Agent`, more for `learner.multi.MultiSeedAgent`): the parameters of same-shape networks
(twin critics, twin safety heads, and the same network across seeds) live stacked along a
leading dimension and are evaluated with batched matmuls. Each agent's modules keep their
own parameters as views into that storage, so acting, weights and checkpoints see ordinary
per-network tensors under the same names as ever. The engine is `learner.stacked`, its
hand-written gradients `learner.gradients`, its optimiser `learner.optim`; what every
learner's agent shares (RNG streams, checks, weights, the flat state) is `learner.base`.
This module keeps re-exporting the names that callers import from here.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable

import numpy as np
import torch

from learner.base import AgentBase, restore_rng
from learner.config import AgentConfig
from learner.networks import ObsView, QNetwork, SafetyCritic, TanhGaussianPolicy
from learner.optim import StackedAdam, adam_state_tensors, adam_step
from learner.replay import RiskReplay, TaskReplay
from learner.stacked import RISK_KEYS, TASK_KEYS, Batch, MetricMean, StackedLearner

__all__ = [
    "ACTING_MODULES",
    "RISK_KEYS",
    "TASK_KEYS",
    "Agent",
    "Batch",
    "StackedAdam",
    "StackedLearner",
    "adam_state_tensors",
    "adam_step",
    "restore_rng",
]

# Names of the networks, in state_dict order; the first three are all a rollout actor needs.
ACTING_MODULES = ("actor", "safety_critic", "recovery")
_TARGET_MODULES = ("qf1_target", "qf2_target", "safety_critic_target")

# Networks that read the task view and the risk view of the observation.
_TASK_VIEW_NETS = ("actor", "qf1", "qf2", "qf1_target", "qf2_target")
_RISK_VIEW_NETS = ("safety_critic", "safety_critic_target", "recovery")


class Agent(AgentBase):
    """SAC + safety critic + recovery policy, on one torch device."""

    ALGORITHM = "recovery-rl"
    GROUP = "MultiSeedAgent"
    MODULES = ("actor", "qf1", "qf2", "safety_critic", "recovery", *_TARGET_MODULES)
    ACTING_MODULES = ACTING_MODULES
    VIEW_RULE = "the task networks share one view, the risk networks another"

    def __init__(self, config: AgentConfig) -> None:
        super().__init__(config)
        cfg = self.config

        def task_view() -> ObsView:
            return ObsView(cfg.task_obs_idx, cfg.obs_offset, cfg.obs_scale)

        def risk_view() -> ObsView:
            return ObsView(cfg.risk_obs_idx, cfg.obs_offset, cfg.obs_scale)

        with self._seeded_init():
            a, h = cfg.act_dim, cfg.hidden
            self.actor = TanhGaussianPolicy(task_view(), a, h)
            self.qf1 = QNetwork(task_view(), a, h)
            self.qf2 = QNetwork(task_view(), a, h)
            self.safety_critic = SafetyCritic(risk_view(), a, h)
            self.recovery = TanhGaussianPolicy(risk_view(), a, h)
        self.qf1_target = copy.deepcopy(self.qf1).requires_grad_(False)
        self.qf2_target = copy.deepcopy(self.qf2).requires_grad_(False)
        self.safety_critic_target = copy.deepcopy(self.safety_critic).requires_grad_(False)
        # One task view and one risk view, shared by every network that reads it: the update
        # normalises each observation batch once, and the views cannot drift apart.
        self._share_views((self.actor.view, self.safety_critic.view))
        for name in self.MODULES:
            getattr(self, name).to(self.device)
        self.log_alpha = self._initial_log_alpha()
        groups = {
            "actor": self._named_parameters("actor"),
            "critic": self._named_parameters("qf1", "qf2"),
            "safety_critic": self._named_parameters("safety_critic"),
            "recovery": self._named_parameters("recovery"),
        }
        if cfg.autotune_alpha:
            groups["alpha"] = [("log_alpha", self.log_alpha)]
        self._optim_params = groups
        # The training engine; it stacks the parameters and owns the optimisers. A
        # MultiSeedAgent later moves this agent into a larger stack.
        self._stack = StackedLearner([self])

    # -- acting ------------------------------------------------------------------------

    @torch.no_grad()
    def act_batch(
        self, obs: np.ndarray, deterministic: bool = False
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Actions to execute for a batch (B, obs_dim), with recovery switching.

        info: "task_action" (B, act_dim) the proposal (store it in the task replay),
        "recovery" (B,) bool, "risk" (B,) Q_risk of the proposal. `deterministic` only
        removes the task policy's sampling noise; the safety switch always applies.
        """
        o = self._obs_tensor(obs, batched=True)
        if deterministic:
            a_task = self.actor.mode(o)
        else:
            a_task, _ = self.actor.sample(o, self._act_gen)
        risk = self.safety_critic.risk(o, a_task)
        if self.config.use_recovery:
            switch = risk > self.config.eps_risk
            if self.device.type == "cpu" and not bool(switch.any()):
                # Most steps do not switch, and on CPU looking costs nothing: the recovery
                # policy need not run (a fifth of a rollout actor's acting time).
                a_exec = a_task
            else:
                # Computed for the whole batch: branch-free and cheap next to a host sync.
                a_exec = torch.where(switch.unsqueeze(-1), self.recovery.mode(o), a_task)
        else:
            switch = torch.zeros_like(risk, dtype=torch.bool)
            a_exec = a_task
        info = {
            "task_action": a_task.cpu().numpy(),
            "recovery": switch.cpu().numpy(),
            "risk": risk.cpu().numpy(),
        }
        return a_exec.cpu().numpy(), info

    @torch.no_grad()
    def risk(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q_risk (max over heads) of a batch of (obs, normalised action) pairs, shape (B,)."""
        o = self._obs_tensor(obs, batched=True)
        return self.safety_critic.risk(o, self._action_tensor(action, len(o))).cpu().numpy()

    @torch.no_grad()
    def recovery_action(self, obs: np.ndarray) -> np.ndarray:
        """The recovery policy's deterministic action for a batch (B, obs_dim)."""
        return self.recovery.mode(self._obs_tensor(obs, batched=True)).cpu().numpy()

    # -- learning ----------------------------------------------------------------------

    def update(self, task_batch: Batch, risk_batch: Batch | None) -> dict[str, float]:
        """One full step: SAC critics, actor, alpha; then safety critic and recovery policy.

        task_batch has TASK_KEYS, risk_batch RISK_KEYS (as the replays sample them).
        risk_batch=None skips the safety part (plain SAC without risk data).
        """
        self._own_stack("update")
        risk = None if risk_batch is None else [risk_batch]
        return self._stack.to_floats(self._stack.update([task_batch], risk))[0]

    def update_risk(self, risk_batch: Batch) -> dict[str, float]:
        """Safety critic + recovery policy only (offline pre-training)."""
        self._own_stack("update_risk")
        return self._stack.to_floats(self._stack.update(None, [risk_batch]))[0]

    def update_many(self, batches: Iterable[tuple[Batch | None, Batch | None]]) -> dict[str, float]:
        """Run update (task, risk) or update_risk (None, risk) for each pair; returns the mean
        metrics, read from the device once at the end rather than after every step."""
        self._own_stack("update_many")
        mean = MetricMean()
        for task, risk in batches:
            mean.add(self._stack.update(_one(task), _one(risk)))
        return mean.result()[0]

    def train_on(
        self,
        task_replay: TaskReplay | None,
        risk_replay: RiskReplay | None,
        n_updates: int,
        batch_size: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> dict[str, float]:
        """n_updates steps on fresh batches drawn from the replays; returns mean metrics.

        Each step samples a task batch, then a risk batch, from `rng` (the draws of
        `update(task_replay.sample(...), risk_replay.sample(...))`) and runs update; without a
        task replay it runs update_risk, without a risk replay plain SAC. Batches go straight
        from the replays into the learner's input buffer, and metrics are read once.
        """
        self._own_stack("train_on")
        rng = np.random.default_rng(self.config.seed) if rng is None else rng
        return self._stack.train_on(
            None if task_replay is None else [task_replay],
            None if risk_replay is None else [risk_replay],
            n_updates,
            batch_size,
            [rng],
        )[0]

    def pretrain(
        self,
        risk_replay: RiskReplay,
        n_updates: int,
        batch_size: int | None = None,
        rng: np.random.Generator | None = None,
        progress: Callable[[int, dict[str, float]], None] | None = None,
    ) -> dict[str, float]:
        """n_updates risk-only steps on violation-enriched batches; returns the last metrics.

        progress(i, metrics) is called after every step (i counts from 1).
        """
        self._own_stack("pretrain")
        bs = self.config.batch_size if batch_size is None else int(batch_size)
        rng = np.random.default_rng(self.config.seed) if rng is None else rng
        stack = self._stack
        metrics: dict[str, torch.Tensor] = {}
        for i in range(1, n_updates + 1):
            metrics = stack.update(None, stack.sample("risk", [risk_replay], bs, [rng]))
            if progress is not None:
                progress(i, stack.to_floats(metrics)[0])
        # Without a progress callback only the last step's metrics leave the device.
        return stack.to_floats(metrics)[0] if metrics else {}

    # -- observation views -------------------------------------------------------------

    def _view_roles(self) -> list[tuple[tuple[str, ...], ObsView]]:
        return [(_TASK_VIEW_NETS, self.actor.view), (_RISK_VIEW_NETS, self.recovery.view)]


def _one(batch: Batch | None) -> list[Batch] | None:
    return None if batch is None else [batch]

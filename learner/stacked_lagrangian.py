"""SAC-Lagrangian's stacked update: S `learner.lagrangian.LagrangianAgent`s of one config at
once, in the engine every learner shares (`learner.stacked.StackEngine`).

One step of every seed, on a task batch and a cost batch (`learner.replay.CostReplay` rows,
one cost column per constraint): the twin reward critics (SAC's loss, `critic_grads`), the
cost critics (`cost_critic_grads`; the K critics of a seed are K stacked members), then the
actor against the updated critics with the multiplier-weighted cost estimates
(`lagrangian_actor_grads`), alpha, and the Polyak targets (rate tau, cost critics included).
The learning stream gives three draws per seed in the order of the sequential update: the
reward critics' next action, the cost critics' next action, the actor's action (`_draws`).

The multipliers are not trained here: the engine reads each agent's PID multipliers at every
step (`LagrangianMember.multipliers_tensor`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, Protocol

import torch
from torch import nn

from learner.gradients import LAGRANGIAN_STEPS, feature_major
from learner.optim import adam_step
from learner.stacked import RISK_KEYS, TASK_KEYS, Batch, StackEngine, StackMember


class LagrangianMember(StackMember, Protocol):
    """What the SAC-Lagrangian engine reads on each agent besides `StackMember`'s."""

    constraints: tuple[str, ...]

    def multipliers_tensor(self) -> torch.Tensor: ...


def _cost_nets(critics: nn.ModuleDict, constraints: Sequence[str]) -> tuple[nn.Module, ...]:
    return tuple(critics[k].net for k in constraints)


class StackedLagrangian(StackEngine):
    """The SAC-Lagrangian update of S agents at once; S = 1 is a lone agent's update."""

    GROUPS: ClassVar[Mapping[str, Callable[[Any], tuple[nn.Module, ...]]]] = {
        "actor": lambda a: (a.actor.net,),
        "critic": lambda a: (a.qf1.net, a.qf2.net),
        "critic_target": lambda a: (a.qf1_target.net, a.qf2_target.net),
        "cost": lambda a: _cost_nets(a.cost_critics, a.constraints),
        "cost_target": lambda a: _cost_nets(a.cost_critics_target, a.constraints),
    }
    OPTIMISED: ClassVar[Mapping[str, str]] = {
        "actor": "actor",
        "critic": "critic",
        "cost_critic": "cost",
    }
    STEPS = LAGRANGIAN_STEPS
    ROLES = ("task", "cost")

    def __init__(self, agents: Sequence[LagrangianMember], compile: bool = False) -> None:
        self.constraints = tuple(agents[0].constraints) if agents else ()
        super().__init__(agents, compile)
        (self.view,) = self.views

    def _fields(self, role: str) -> tuple[tuple[str, ...], int | None]:
        return (TASK_KEYS, None) if role == "task" else (RISK_KEYS, len(self.constraints))

    def _check_batch(self, role: str, batch: Batch) -> None:
        signal = "reward" if role == "task" else "cost"
        n = len(batch["obs"])
        want = (n, len(self.constraints)) if role == "cost" else (n,)
        got = tuple(batch[signal].shape)
        if got != want:
            raise ValueError(f"{signal} has shape {got}, expected {want}")

    @torch.no_grad()
    def update(
        self,
        task: Sequence[Batch] | torch.Tensor | None,
        cost: Sequence[Batch] | torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """One step of every seed; metrics are (S,) tensors, left on the device.

        task and cost: per-seed dicts or packed rows, both required (sac-lag has no
        risk-only update)."""
        if task is None or cost is None:
            raise ValueError("sac-lag trains on a task batch and a cost batch together")
        metrics = self._step(self._rows("task", task), self._rows("cost", cost))
        for a in self.agents:
            a.updates += 1
            a.version += 1
        return metrics

    def _multipliers(self) -> torch.Tensor:
        """The seeds' multipliers now, (S, K) on the device in float32."""
        lam = torch.stack([a.multipliers_tensor() for a in self.agents])
        return lam.to(self.device, torch.float32)

    def _draws(self, task_size: int, cost_size: int) -> tuple[torch.Tensor, ...]:
        """The step's three standard-normal draws (S, B, act_dim), each seed from its own
        stream in the sequential update's order and shapes: the reward critics' next action
        (task batch), the cost critics' next action (cost batch), the actor's (task batch)."""
        task = self._noise_buffer("task", task_size, 2)
        cost = self._noise_buffer("cost", cost_size, 1)
        for s, a in enumerate(self.agents):
            for buf in (task[0, s], cost[0, s], task[1, s]):
                buf.normal_(generator=a._learn_gen)
        return task[0], cost[0], task[1]

    def _step(self, task_rows: torch.Tensor, cost_rows: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg, nets, fn, opt = self.config, self.nets, self._fns, self.optimizers
        view = self.view
        obs, act_cols, signal, next_obs, done_col = self.columns["task"]
        act = task_rows[..., act_cols].transpose(1, 2)
        rew, done = task_rows[..., signal], task_rows[..., done_col]
        x = feature_major(view(task_rows[..., obs]))
        x_next = feature_major(view(task_rows[..., next_obs]))
        c_obs, c_act_cols, c_signal, c_next_obs, c_done_col = self.columns["cost"]
        c_act = cost_rows[..., c_act_cols].transpose(1, 2)
        c_cost = cost_rows[..., c_signal].transpose(1, 2)
        c_done = cost_rows[..., c_done_col]
        c_x = feature_major(view(cost_rows[..., c_obs]))
        c_x_next = feature_major(view(cost_rows[..., c_next_obs]))
        noise = self._draws(task_rows.shape[1], cost_rows.shape[1])
        alpha = self.log_alpha.exp().unsqueeze(1)

        grads, critic_loss, q_mean = fn["critic"](
            nets["critic"].operands(),
            nets["critic_target"].operands(),
            nets["actor"].operands(),
            x, x_next, act, rew, done, noise[0], alpha, cfg.reward_scale, cfg.gamma,
        )  # fmt: skip
        cost_grads, cost_loss = fn["cost_critic"](
            nets["cost"].operands(),
            nets["cost_target"].operands(),
            nets["actor"].operands(),
            c_x, c_x_next, c_act, c_cost, c_done, noise[1], cfg.gamma_safe,
        )  # fmt: skip
        # The two critic steps are independent of each other: one kernel call does both.
        adam_step([(opt["critic"], grads), (opt["cost_critic"], cost_grads)])
        # Against the critics just updated, as the sequential update does.
        grads, actor_loss, logp, qc_pi = fn["actor"](
            nets["actor"].operands(),
            nets["critic"].operands(),
            nets["cost"].operands(),
            x, noise[2], alpha, self._multipliers(),
        )  # fmt: skip
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "q_mean": q_mean,
            "entropy": -logp.mean(1),
            "cost_critic_loss": cost_loss,
        }
        cost_q = qc_pi.mean(2)
        for i, name in enumerate(self.constraints):
            metrics[f"cost_q_{name}"] = cost_q[:, i]
        self._actor_alpha_step(grads, logp, metrics)

        nets["critic_target"].lerp_from(nets["critic"], cfg.tau)
        nets["cost_target"].lerp_from(nets["cost"], cfg.tau)
        return metrics

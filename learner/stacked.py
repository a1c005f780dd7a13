"""The training engine: the update of S agents of one config at once.

S = 1 for a lone agent, more for a group (`learner.multi.MultiSeedAgent`,
`learner.lagrangian.LagrangianGroup`). The parameters of same-shape networks (twin critics,
twin safety heads, a constraint's cost critics, and the same network across seeds) live
stacked along a leading dimension (`_Stacked`) and are evaluated with batched matmuls; each
agent's modules keep their own parameters as views into that storage. `StackEngine` is what
every learner's engine shares (stacking, optimisers, batches, noise, the update loop);
`StackedLearner` is Recovery RL's and plain SAC's update, `learner.stacked_lagrangian`
SAC-Lagrangian's. The steps' gradients are `learner.gradients`, the optimiser `learner.optim`.

The engine reads and sets what `StackMember` names on each agent; it does not import the
agents' modules (which build an engine for every agent).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, Protocol

import numpy as np
import torch
from torch import nn

from learner.config import AgentConfig
from learner.gradients import STEPS, feature_major
from learner.memory import keep_freed_memory
from learner.networks import ObsView
from learner.optim import StackedAdam, adam_step
from learner.precision import low_dtype, resolve_precision
from learner.replay import row_layout

TASK_KEYS = ("obs", "action", "reward", "next_obs", "done")
RISK_KEYS = ("obs", "action", "cost", "next_obs", "done")

Batch = Mapping[str, np.ndarray]


class StackMember(Protocol):
    """What a `StackEngine` reads and sets on each agent it trains (`learner.base.AgentBase`):
    its networks (named by the engine's GROUPS), alpha, the optimiser groups, the learning
    RNG, the counters and the observation views."""

    config: AgentConfig
    device: torch.device
    log_alpha: torch.Tensor
    optimizers: dict[str, StackedAdam]
    updates: int
    risk_updates: int
    version: int
    _optim_params: dict[str, list[tuple[str, torch.Tensor]]]
    _learn_gen: torch.Generator
    _stack: StackEngine

    def _views(self) -> list[ObsView]: ...

    def _share_views(self, views: Sequence[ObsView]) -> None: ...


class _Stacked:
    """Same-shape networks (G of them) with their parameters stacked along a leading dim.

    params[l] is layer tensor l: weights (G, out, in), biases (G, out, 1) so that they
    broadcast over the batch as they are; a group of one is kept 2-D, without G, for
    plain matmuls. The modules' own parameters become views of the slices, so module code,
    optimisers and checkpoints keep seeing ordinary per-network tensors while the update
    runs one batched matmul for all G.
    """

    def __init__(self, nets: Sequence[nn.Module], low: torch.dtype | None = None) -> None:
        names = [n for n, _ in nets[0].named_parameters()]
        self.low = low
        self.params: list[torch.Tensor] = []
        self.members: list[list[nn.Parameter]] = []
        for name in names:
            ps = [net.get_parameter(name) for net in nets]
            stacked = torch.stack([p.detach() for p in ps]) if len(ps) > 1 else ps[0].detach()
            if stacked.dim() == (2 if len(ps) > 1 else 1):
                stacked = stacked.unsqueeze(-1)
            stacked = stacked.clone(memory_format=torch.contiguous_format)
            for p, view in zip(ps, self._split(stacked, ps), strict=True):
                p.data = view
            self.params.append(stacked)
            self.members.append(ps)

    @staticmethod
    def _split(stacked: torch.Tensor, ps: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        return stacked.view(len(ps), *ps[0].shape).unbind(0)

    def operands(self) -> Sequence[torch.Tensor]:
        """The tensors a step computes with: the parameters, and in a low precision (see
        `learner.precision`) a copy of the hidden weight in it. Cast afresh on every call,
        since the parameters change between the steps of one update."""
        if self.low is None:
            return self.params
        return (*self.params, self.params[2].to(self.low))

    @torch.no_grad()
    def lerp_from(self, source: _Stacked, tau: float) -> None:
        for t, s in zip(self.params, source.params, strict=True):
            t.lerp_(s, tau)


class StackEngine:
    """What every stacked update shares: S agents of one config, their networks stacked,
    their optimisers, packed batches and noise, and the loop of `train_on`.

    Seeds never interact: each has its own parameters (slices of the stacked tensors), Adam
    state, learning RNG and counters, so a seed's result equals that agent's update alone.
    Batches are packed rows (S, B, row_width) as the replays' `sample_rows` writes them.

    A subclass names its stacked network groups (GROUPS), the group each optimiser steps
    (OPTIMISED; "alpha" steps the stacked log_alpha), its loss-and-gradient functions
    (STEPS), its two batch roles (ROLES, each with its fields in `_fields`) and `update`.
    """

    GROUPS: ClassVar[Mapping[str, Callable[[Any], tuple[nn.Module, ...]]]]
    OPTIMISED: ClassVar[Mapping[str, str]]
    STEPS: ClassVar[Mapping[str, Callable[..., Any]]]
    ROLES: ClassVar[tuple[str, str]]

    def __init__(self, agents: Sequence[StackMember], compile: bool = False) -> None:
        if not agents:
            raise ValueError(f"{type(self).__name__} needs at least one agent")
        self.agents = list(agents)
        self.size = len(self.agents)
        self.config = cfg = self.agents[0].config
        self.device = self.agents[0].device
        if self.device.type == "cpu":
            keep_freed_memory()
        self.views = self.agents[0]._views()
        for a in self.agents[1:]:
            a._share_views(self.views)
        self.precision = resolve_precision(cfg.precision, self.device, cfg.hidden, cfg.batch_size)
        low = low_dtype(self.precision.precision)
        self.nets = {
            name: _Stacked([m for a in self.agents for m in members(a)], low)
            for name, members in self.GROUPS.items()
        }
        self.log_alpha = torch.stack([a.log_alpha.detach() for a in self.agents])
        for a, view in zip(self.agents, self.log_alpha.unbind(0), strict=True):
            a.log_alpha.data = view
        self.optimizers = self._optimizers()
        for a in self.agents:
            a.optimizers = self.optimizers
            a._stack = self

        # Per role: (field names, width of its signal: None for a scalar) and the packed
        # row's columns of each field, in that order.
        self.fields = {role: self._fields(role) for role in self.ROLES}
        self.columns: dict[str, tuple[slice, slice, int | slice, slice, int]] = {}
        self.row_widths: dict[str, int] = {}
        for role, (_, signal_dim) in self.fields.items():
            layout = row_layout(cfg.obs_dim, cfg.act_dim, signal_dim or 1)
            signal = layout["signal"] if signal_dim else layout["signal"].start
            self.columns[role] = (
                layout["obs"], layout["action"], signal, layout["next_obs"], layout["done"].start
            )  # fmt: skip
            self.row_widths[role] = layout["done"].stop
        self._staging: dict[tuple[str, int], np.ndarray] = {}
        self._noise_bufs: dict[tuple[str, int, int], torch.Tensor] = {}
        self._fns: dict[str, Callable[..., Any]] = dict(self.STEPS)
        if compile:
            self.compile()

    def _optimizers(self) -> dict[str, StackedAdam]:
        """One StackedAdam per optimiser group, over the stacked tensors it steps."""
        optimizers: dict[str, StackedAdam] = {}
        for name in self.agents[0]._optim_params:
            if name == "alpha":
                params = [self.log_alpha]
                members = [[a.log_alpha for a in self.agents]]
            else:
                stack = self.nets[self.OPTIMISED[name]]
                params, members = stack.params, stack.members
            opt = StackedAdam(params, members, self.size, self.config.lr)
            for a in self.agents:  # an agent that trained before keeps its moments
                old = a.optimizers.get(name)
                for _, p in a._optim_params[name]:
                    if old is not None and p in old.state:
                        opt.load_member(p, old.state[p])
            opt.refresh()
            optimizers[name] = opt
        return optimizers

    def _fields(self, role: str) -> tuple[tuple[str, ...], int | None]:
        """A role's batch fields (obs, action, signal, next_obs, done) and its signal's
        width (None: one scalar per sample)."""
        raise NotImplementedError

    def _actor_alpha_step(
        self, grads: list[torch.Tensor], logp: torch.Tensor, metrics: dict[str, torch.Tensor]
    ) -> None:
        """Adam on the actor's gradients and, with autotuned alpha, on log alpha's, in one
        kernel call (alpha's step does not depend on the actor's); adds ``alpha_loss`` and
        ``alpha`` to `metrics`."""
        cfg, opt = self.config, self.optimizers
        items = [(opt["actor"], grads)]
        if cfg.autotune_alpha:
            shifted = (logp + cfg.target_entropy).mean(1)
            # alpha_loss = -mean(log_alpha * (logp + target)), so its gradient is -shifted.
            metrics["alpha_loss"] = -self.log_alpha * shifted
            items.append((opt["alpha"], [-shifted]))
        adam_step(items)
        metrics["alpha"] = self.log_alpha.exp()

    def compile(self) -> None:
        """Run the steps' loss-and-gradient functions through torch.compile.

        Off by default: on the CPU measured (2 cores, torch 2.13) compiled updates ran
        slower than these eager ones, after minutes of compilation on the first update.
        Results agree to float tolerance.
        """
        self._fns = {
            k: torch.compile(f, fullgraph=True, dynamic=False) for k, f in self.STEPS.items()
        }

    # -- batches -----------------------------------------------------------------------

    def pack(self, role: str, batches: Sequence[Batch]) -> torch.Tensor:
        """Per-seed field dicts -> packed rows on the device, (S, B, row_width)."""
        keys, _ = self.fields[role]
        if len(batches) != self.size:
            raise ValueError(f"{len(batches)} {role} batches for {self.size} seeds")
        for b in batches:
            missing = [k for k in keys if k not in b]
            if missing:
                raise KeyError(f"batch lacks {missing}; expected keys {list(keys)}")
            self._check_batch(role, b)
        n = len(batches[0]["obs"])
        rows = self._stage(role, n)
        cols = self.columns[role]
        for s, b in enumerate(batches):
            for key, col in zip(keys, cols, strict=True):
                value = np.asarray(b[key], dtype=np.float32)
                rows[s, :, col] = value.reshape(n) if isinstance(col, int) else value
        return self._to_device(rows)

    def _check_batch(self, role: str, batch: Batch) -> None:
        """Raise ValueError for a batch the packing would take wrongly (none by default)."""

    def sample(
        self,
        role: str,
        replays: Sequence[Any],
        batch_size: int,
        rngs: Sequence[np.random.Generator],
    ) -> torch.Tensor:
        """One batch per seed from that seed's replay and rng, packed on the device."""
        rows = self._stage(role, batch_size)
        for s, (replay, rng) in enumerate(zip(replays, rngs, strict=True)):
            replay.sample_rows(batch_size, rng, out=rows[s])
        return self._to_device(rows)

    def _stage(self, role: str, batch_size: int) -> np.ndarray:
        # Reused every step: on CPU the update reads it in place, and a copy to CUDA from
        # pageable memory has consumed it by the time the copy call returns.
        key = (role, batch_size)
        if key not in self._staging:
            shape = (self.size, batch_size, self.row_widths[role])
            self._staging[key] = np.zeros(shape, np.float32)
        return self._staging[key]

    def _to_device(self, rows: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(rows).to(self.device, non_blocking=True)

    def _noise_buffer(self, role: str, batch_size: int, draws: int) -> torch.Tensor:
        """A reused buffer (draws, S, B, act_dim) for standard-normal draws."""
        key = (role, batch_size, draws)
        buf = self._noise_bufs.get(key)
        if buf is None:
            shape = (draws, self.size, batch_size, self.config.act_dim)
            buf = self._noise_bufs[key] = torch.empty(shape, device=self.device)
        return buf

    def _noise(self, role: str, batch_size: int, draws: int = 2) -> torch.Tensor:
        """`draws` standard-normal draws (draws, S, B, act_dim), each seed from its own
        stream, in the order and shapes of the policies' sample() calls."""
        buf = self._noise_buffer(role, batch_size, draws)
        for j in range(draws):
            for s, a in enumerate(self.agents):
                buf[j, s].normal_(generator=a._learn_gen)
        return buf

    # -- the update --------------------------------------------------------------------

    def update(
        self,
        task: Sequence[Batch] | torch.Tensor | None,
        other: Sequence[Batch] | torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """One step of every seed on its batches of the two roles; metrics are (S,)
        tensors, left on the device."""
        raise NotImplementedError

    def _rows(self, role: str, batch: Sequence[Batch] | torch.Tensor) -> torch.Tensor:
        return batch if isinstance(batch, torch.Tensor) else self.pack(role, batch)

    def train_on(
        self,
        task_replays: Sequence[Any] | None,
        other_replays: Sequence[Any] | None,
        n_updates: int,
        batch_size: int | None,
        rngs: Sequence[np.random.Generator],
    ) -> list[dict[str, float]]:
        """n_updates steps on batches sampled from each seed's replays (the task replays,
        then the second role's); per-seed means."""
        bs = self.config.batch_size if batch_size is None else int(batch_size)
        if len(rngs) != self.size:
            raise ValueError(f"{len(rngs)} rngs for {self.size} seeds")
        task_role, other_role = self.ROLES
        mean = MetricMean()
        for _ in range(int(n_updates)):
            # Per seed the task batch is drawn before the other, as update() callers do.
            task = None if task_replays is None else self.sample(task_role, task_replays, bs, rngs)
            other = (
                None if other_replays is None else self.sample(other_role, other_replays, bs, rngs)
            )
            mean.add(self.update(task, other))
        return mean.result() if n_updates > 0 else [{} for _ in range(self.size)]

    @staticmethod
    def to_floats(metrics: Mapping[str, torch.Tensor]) -> list[dict[str, float]]:
        """Per-seed dicts of host floats, with one device-to-host transfer for all."""
        values = torch.stack([v.float() for v in metrics.values()]).t().tolist()
        return [dict(zip(metrics, row, strict=True)) for row in values]


class StackedLearner(StackEngine):
    """Recovery RL's and plain SAC's update of S agents (`learner.agent.Agent`) at once;
    S = 1 is a lone Agent's update. A full update is SAC's step on a task batch, then the
    safety critic's and the recovery policy's on a risk batch."""

    GROUPS: ClassVar[Mapping[str, Callable[[Any], tuple[nn.Module, ...]]]] = {
        "actor": lambda a: (a.actor.net,),
        "critic": lambda a: (a.qf1.net, a.qf2.net),
        "critic_target": lambda a: (a.qf1_target.net, a.qf2_target.net),
        "safety": lambda a: (a.safety_critic.head1, a.safety_critic.head2),
        "safety_target": lambda a: (a.safety_critic_target.head1, a.safety_critic_target.head2),
        "recovery": lambda a: (a.recovery.net,),
    }
    OPTIMISED: ClassVar[Mapping[str, str]] = {
        "actor": "actor",
        "critic": "critic",
        "safety_critic": "safety",
        "recovery": "recovery",
    }
    STEPS = STEPS
    ROLES = ("task", "risk")

    def __init__(self, agents: Sequence[StackMember], compile: bool = False) -> None:
        super().__init__(agents, compile)
        self.task_view, self.risk_view = self.views
        # Both roles' rows have one layout (a scalar signal).
        self._obs, self._act, self._signal, self._next_obs, self._done = self.columns["task"]

    def _fields(self, role: str) -> tuple[tuple[str, ...], int | None]:
        return (TASK_KEYS if role == "task" else RISK_KEYS), None

    @torch.no_grad()
    def update(
        self,
        task: Sequence[Batch] | torch.Tensor | None,
        risk: Sequence[Batch] | torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """One step of every seed; metrics are (S,) tensors, left on the device.

        task and risk: per-seed dicts or packed rows. With a task batch this is a full
        update (risk=None: plain SAC); without, a risk-only update.
        """
        if task is None and risk is None:
            raise ValueError("an update needs a task batch, a risk batch or both")
        metrics: dict[str, torch.Tensor] = {}
        if task is not None:
            metrics.update(self._sac_step(self._rows("task", task)))
        if risk is not None:
            metrics.update(self._risk_step(self._rows("risk", risk)))
        for a in self.agents:
            if task is not None:
                a.updates += 1
            else:
                a.risk_updates += 1
            a.version += 1
        return metrics

    def _sac_step(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg, nets, fn, opt = self.config, self.nets, self._fns, self.optimizers
        act = rows[..., self._act].transpose(1, 2)
        rew, done = rows[..., self._signal], rows[..., self._done]
        x = feature_major(self.task_view(rows[..., self._obs]))
        x_next = feature_major(self.task_view(rows[..., self._next_obs]))
        noise = self._noise("task", rows.shape[1])
        alpha = self.log_alpha.exp().unsqueeze(1)

        grads, critic_loss, q_mean = fn["critic"](
            nets["critic"].operands(),
            nets["critic_target"].operands(),
            nets["actor"].operands(),
            x, x_next, act, rew, done, noise[0], alpha, cfg.reward_scale, cfg.gamma,
        )  # fmt: skip
        adam_step([(opt["critic"], grads)])
        # Against the critics just updated, as the sequential SAC update does.
        grads, actor_loss, logp = fn["actor"](
            nets["actor"].operands(), nets["critic"].operands(), x, noise[1], alpha
        )
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "q_mean": q_mean,
            "entropy": -logp.mean(1),
        }
        self._actor_alpha_step(grads, logp, metrics)
        nets["critic_target"].lerp_from(nets["critic"], cfg.tau)
        return metrics

    def _risk_step(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg, nets, fn, opt = self.config, self.nets, self._fns, self.optimizers
        act = rows[..., self._act].transpose(1, 2)
        cost, done = rows[..., self._signal], rows[..., self._done]
        x = feature_major(self.risk_view(rows[..., self._obs]))
        x_next = feature_major(self.risk_view(rows[..., self._next_obs]))
        task_next = feature_major(self.task_view(rows[..., self._next_obs]))
        noise = self._noise("risk", rows.shape[1])

        grads, risk_loss, risk_mean, risk_target_mean = fn["safety"](
            nets["safety"].operands(),
            nets["safety_target"].operands(),
            nets["actor"].operands(),
            x, x_next, task_next, act, cost, done, noise[0], cfg.gamma_safe,
        )  # fmt: skip
        adam_step([(opt["safety_critic"], grads)])
        grads, recovery_loss = fn["recovery"](
            nets["recovery"].operands(), nets["safety"].operands(), x, noise[1]
        )
        adam_step([(opt["recovery"], grads)])

        nets["safety_target"].lerp_from(nets["safety"], cfg.tau_safe)
        return {
            "risk_loss": risk_loss,
            "risk_mean": risk_mean,
            "risk_target_mean": risk_target_mean,
            "recovery_risk": recovery_loss,
        }


class MetricMean:
    """Running sum of per-step metric dicts of (S,) tensors, kept on the device."""

    def __init__(self) -> None:
        self.keys: tuple[str, ...] | None = None
        self.total: torch.Tensor | None = None
        self.count = 0

    def add(self, metrics: Mapping[str, torch.Tensor]) -> None:
        keys = tuple(metrics)
        values = torch.stack([v.float() for v in metrics.values()])
        if self.total is None:
            self.keys, self.total = keys, values.double()
        elif keys != self.keys:
            raise ValueError(f"metrics {keys} differ from earlier steps' {self.keys}")
        else:
            self.total.add_(values)
        self.count += 1

    def result(self) -> list[dict[str, float]]:
        if self.total is None or self.keys is None:
            return [{}]
        rows = (self.total / self.count).t().tolist()
        return [dict(zip(self.keys, row, strict=True)) for row in rows]

"""SAC-Lagrangian with PID multipliers: the second safe learner (docs/design/SAFE_RL.md).

The constraints a config enforces (e.g. force, budget, flow) are per-step costs c_i in {0, 1}.
Next to SAC's twin reward critics, the agent keeps one cost critic per constraint, a single
Q-network Q_c_i(s, a) each, trained towards

    y_i = c_i + gamma_safe * (1 - done) * Q_c_i'(s', a'),   a' ~ pi(s')

with a Polyak-averaged target (rate tau), and one Lagrange multiplier lambda_i per constraint.
The actor minimises SAC's loss plus the weighted cost estimates, normalised by the weights:

    L_pi = mean(alpha * log pi(a|s) - min(Q_1, Q_2)(s, a) + sum_i lambda_i Q_c_i(s, a))
           / (1 + sum_i lambda_i),                          a ~ pi(s) (reparameterised)

The multipliers are not learned by gradient: a PID rule (Stooke, Achiam and Abbeel 2020,
"Responsive Safety in Reinforcement Learning by PID Lagrangian Methods") sets them from the
measured episode cost J_c of recent training episodes. Every `lagrange_window` finished
episodes (`observe_episode_costs`), with J_c their mean cost per constraint and
e = J_c - cost_limit:

    I       <- max(0, I + e)                     (integral, clamped: no wind-up below the limit)
    lambda  <- max(0, Kp e + Ki I + Kd max(0, J_c - J_c_prev))

(no derivative term on the first step). There is no recovery policy and no safety switch:
`act` returns the task policy's action with ``recovery`` False and, as ``risk``, the weighted
cost estimate sum_i lambda_i Q_c_i(s, a) / (1 + sum_i lambda_i) of that action.

The update runs in the stacked engine every learner shares (`learner.stacked_lagrangian`,
hand-written gradients and a stacked Adam): a lone agent is a stack of one, and the seeds of a
`LagrangianGroup` are updated together, each exactly as it would be alone. The agent shares
`learner.Agent`'s base (`learner.base.AgentBase`: RNG streams, checks, acting weights, the
flat state) and has the interfaces the rest of the project uses: acting (`act`,
`act_batch`), weights for rollout actors (`get_weights`, `set_weights`; the actor, the cost
critics and the multipliers), the full state for checkpoints under flat names in the same
conventions (``<module>.<param>``, ``optim.<group>.<param>.{step,exp_avg,exp_avg_sq}``,
``counters.*``, ``rng.*``, plus ``lagrange.*``), and `train_on` on the learner's two replays
(the task replay and a `learner.replay.CostReplay`). `make_agent` builds the agent a config
names; `LagrangianGroup` is several seeds of one config for a group learner.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from learner.agent import Agent
from learner.base import AgentBase, SeedGroupBase
from learner.config import AgentConfig
from learner.networks import ObsView, QNetwork, TanhGaussianPolicy
from learner.replay import CostReplay, TaskReplay
from learner.stacked_lagrangian import StackedLagrangian

#: Networks in state_dict order, and those a rollout actor needs to act and report its risk.
MODULES = ("actor", "qf1", "qf2", "cost_critics", "qf1_target", "qf2_target", "cost_critics_target")
ACTING_MODULES = ("actor", "cost_critics")
#: PID state (float64 vectors, one entry per constraint) and its counters.
_PID_VECTORS = ("multiplier", "integral", "prev_cost", "window_sum")
_PID_COUNTS = ("window_count", "steps")
MULTIPLIER_KEY = "lagrange.multiplier"
# Networks that read the one observation view, besides the cost critics.
_VIEW_NETS = ("actor", "qf1", "qf2", "qf1_target", "qf2_target")

Batch = Mapping[str, np.ndarray]


def make_agent(config: AgentConfig) -> Agent | LagrangianAgent:
    """The agent `config.algorithm` names: `learner.Agent` (recovery-rl, plain SAC with
    use_recovery=False) or `LagrangianAgent` (sac-lag)."""
    return LagrangianAgent(config) if config.algorithm == "sac-lag" else Agent(config)


class LagrangianAgent(AgentBase):
    """SAC + one cost critic and one PID Lagrange multiplier per constraint (module doc)."""

    ALGORITHM = "sac-lag"
    GROUP = "LagrangianGroup"
    MODULES = MODULES
    ACTING_MODULES = ACTING_MODULES
    VIEW_RULE = "every sac-lag network reads one view"

    def __init__(self, config: AgentConfig) -> None:
        super().__init__(config)
        cfg = self.config
        self.constraints = tuple(cfg.constraints)
        # One normalised view of the observation for every network (the task view): the
        # cost critics judge the task policy's actions on what the task policy sees.
        view = ObsView(cfg.task_obs_idx, cfg.obs_offset, cfg.obs_scale)
        with self._seeded_init():
            a, h = cfg.act_dim, cfg.hidden
            self.actor = TanhGaussianPolicy(view, a, h)
            self.qf1 = QNetwork(view, a, h)
            self.qf2 = QNetwork(view, a, h)
            self.cost_critics = nn.ModuleDict({k: QNetwork(view, a, h) for k in self.constraints})
        self.qf1_target = copy.deepcopy(self.qf1).requires_grad_(False)
        self.qf2_target = copy.deepcopy(self.qf2).requires_grad_(False)
        self.cost_critics_target = copy.deepcopy(self.cost_critics).requires_grad_(False)
        self._share_views((view,))
        for name in MODULES:
            getattr(self, name).to(self.device)
        self.log_alpha = self._initial_log_alpha()
        groups = {
            "actor": self._named_parameters("actor"),
            "critic": self._named_parameters("qf1", "qf2"),
            "cost_critic": self._named_parameters("cost_critics"),
        }
        if cfg.autotune_alpha:
            groups["alpha"] = [("log_alpha", self.log_alpha)]
        self._optim_params = groups
        k = len(self.constraints)
        self._pid = {name: torch.zeros(k, dtype=torch.float64) for name in _PID_VECTORS}
        self._pid_counts = dict.fromkeys(_PID_COUNTS, 0)
        # risk_updates stays 0 (sac-lag has no risk-only updates); version also counts the
        # multipliers' changes, which are acting weights too.
        # The training engine; a LagrangianGroup later moves this agent into a larger stack.
        self._stack = StackedLagrangian([self])

    @property
    def view(self) -> ObsView:
        """The observation view every network reads."""
        return self.actor.view

    # -- the multipliers ---------------------------------------------------------------

    @property
    def multipliers(self) -> np.ndarray:
        """lambda_i, one per constraint (in `config.constraints` order)."""
        return self._pid["multiplier"].numpy().copy()

    def multipliers_tensor(self) -> torch.Tensor:
        """lambda_i as the float64 CPU tensor the PID rule keeps (read by the update)."""
        return self._pid["multiplier"]

    def lagrange_info(self) -> dict[str, float]:
        """``lagrange_<constraint>``: the multipliers, by name (for metrics records)."""
        return {
            f"lagrange_{k}": float(v)
            for k, v in zip(self.constraints, self._pid["multiplier"].tolist(), strict=True)
        }

    def observe_episode_costs(self, costs: np.ndarray) -> int:
        """Finished training episodes' costs (n, n_constraints), in the order they ended; a
        PID step runs after every `lagrange_window` of them. Returns the PID steps taken."""
        c = np.asarray(costs, np.float64)
        k = len(self.constraints)
        if c.size == 0:
            return 0
        if c.ndim != 2 or c.shape[1] != k or not np.all(np.isfinite(c)):
            raise ValueError(f"episode costs have shape {c.shape}, expected finite (n, {k})")
        steps = 0
        for row in c:
            self._pid["window_sum"] += torch.from_numpy(row)
            self._pid_counts["window_count"] += 1
            if self._pid_counts["window_count"] >= self.config.lagrange_window:
                self.pid_step(self._pid["window_sum"] / self._pid_counts["window_count"])
                self._pid["window_sum"].zero_()
                self._pid_counts["window_count"] = 0
                steps += 1
        return steps

    def pid_step(self, episode_cost: torch.Tensor | np.ndarray) -> np.ndarray:
        """One PID step on the measured mean episode cost J_c (per constraint); returns the
        new multipliers."""
        cfg, pid = self.config, self._pid
        j = torch.as_tensor(np.asarray(episode_cost, np.float64))
        if j.shape != pid["multiplier"].shape:
            raise ValueError(
                f"episode cost has shape {tuple(j.shape)}, expected {(len(self.constraints),)}"
            )
        err = j - cfg.cost_limit
        pid["integral"] = torch.clamp(pid["integral"] + err, min=0.0)
        rise = torch.clamp(j - pid["prev_cost"], min=0.0)
        if self._pid_counts["steps"] == 0:
            rise = torch.zeros_like(rise)  # no previous measurement: no derivative kick
        pid["prev_cost"] = j.clone()
        lam = cfg.lagrange_kp * err + cfg.lagrange_ki * pid["integral"] + cfg.lagrange_kd * rise
        pid["multiplier"] = torch.clamp(lam, min=0.0)
        self._pid_counts["steps"] += 1
        self.version += 1
        return self.multipliers

    # -- acting ------------------------------------------------------------------------

    @torch.no_grad()
    def act_batch(
        self, obs: np.ndarray, deterministic: bool = False
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Actions for a batch (B, obs_dim); info as `Agent.act_batch`: "task_action" (the
        action itself), "recovery" (always False), "risk" (the weighted cost estimate)."""
        o = self._obs_tensor(obs, batched=True)
        if deterministic:
            a = self.actor.mode(o)
        else:
            a, _ = self.actor.sample(o, self._act_gen)
        risk = self._weighted_cost(o, a)
        a_np = a.cpu().numpy()
        info = {
            "task_action": a_np.copy(),
            "recovery": np.zeros(len(a_np), bool),
            "risk": risk.cpu().numpy(),
        }
        return a_np, info

    @torch.no_grad()
    def cost_values(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q_c_i of a batch of (obs, normalised action) pairs, shape (B, n_constraints)."""
        o = self._obs_tensor(obs, batched=True)
        a = self._action_tensor(action, len(o))
        return self._costs(self.cost_critics, o, a).cpu().numpy()

    @torch.no_grad()
    def risk(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The weighted cost estimate of (obs, action) pairs, shape (B,) (the act info's risk)."""
        o = self._obs_tensor(obs, batched=True)
        return self._weighted_cost(o, self._action_tensor(action, len(o))).cpu().numpy()

    def recovery_action(self, obs: np.ndarray) -> np.ndarray:
        raise ValueError("sac-lag has no recovery policy")

    # -- learning ----------------------------------------------------------------------

    def update(self, task_batch: Batch, cost_batch: Batch) -> dict[str, float]:
        """One step: reward critics, cost critics, actor, alpha, targets. task_batch has
        obs, action, reward, next_obs, done; cost_batch obs, action, cost (B, n), next_obs,
        done. Returns the step's metrics."""
        self._own_stack("update")
        stack = self._stack
        return self._finish_metrics(stack.to_floats(stack.update([task_batch], [cost_batch]))[0])

    def train_on(
        self,
        task_replay: TaskReplay | None,
        risk_replay: CostReplay | None,
        n_updates: int,
        batch_size: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> dict[str, float]:
        """n_updates steps, each on a task batch and then a cost batch drawn uniformly from
        the replays with `rng`; returns the mean metrics (the multipliers as they are now)."""
        _check_replays(task_replay, risk_replay)
        self._own_stack("train_on")
        rng = np.random.default_rng(self.config.seed) if rng is None else rng
        n = int(n_updates)
        [means] = self._stack.train_on([task_replay], [risk_replay], n, batch_size, [rng])
        return self._finish_metrics(means) if n else {}

    def pretrain(self, *args: Any, **kwargs: Any) -> dict[str, float]:
        raise ValueError(
            "sac-lag has no safety critic or recovery policy to pre-train on offline data"
        )

    def update_risk(self, risk_batch: Batch) -> dict[str, float]:
        raise ValueError("sac-lag has no risk-only update (no safety critic)")

    def _finish_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        metrics.update(self.lagrange_info())
        return metrics

    # -- the acting weights and the state beyond the networks --------------------------

    def _extra_weights(self) -> dict[str, torch.Tensor]:
        return {MULTIPLIER_KEY: self._pid["multiplier"]}

    def _load_extra_weights(self, tensors: Mapping[str, torch.Tensor]) -> None:
        self._pid["multiplier"] = tensors[MULTIPLIER_KEY].clone()

    def _extra_state(self) -> dict[str, torch.Tensor]:
        """The PID state: its vectors and counters, under ``lagrange.*``."""
        out = {f"lagrange.{name}": self._pid[name].clone() for name in _PID_VECTORS}
        for name in _PID_COUNTS:
            out[f"lagrange.{name}"] = torch.tensor(self._pid_counts[name], dtype=torch.int64)
        return out

    def _load_extra_state(self, state: Mapping[str, torch.Tensor]) -> None:
        for name in _PID_VECTORS:
            self._pid[name] = state[f"lagrange.{name}"].detach().cpu().clone()
        for name in _PID_COUNTS:
            self._pid_counts[name] = int(state[f"lagrange.{name}"])

    # -- helpers -----------------------------------------------------------------------

    def _costs(self, critics: nn.ModuleDict, obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(B, n_constraints): each constraint's critic on (obs, a)."""
        return torch.stack([critics[k](obs, a) for k in self.constraints], dim=1)

    def _weighted_cost(self, obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        lam = self._pid["multiplier"].to(self.device, torch.float32)
        return (self._costs(self.cost_critics, obs, a) @ lam) / (1.0 + lam.sum())

    def _view_roles(self) -> list[tuple[tuple[str, ...], ObsView]]:
        costs = [
            f"{m}.{k}" for m in ("cost_critics", "cost_critics_target") for k in self.constraints
        ]
        return [((*_VIEW_NETS, *costs), self.actor.view)]


def _check_replays(task_replay: Any, cost_replay: Any) -> None:
    if task_replay is None or cost_replay is None:
        raise ValueError("sac-lag trains on a task replay and a cost replay together")
    if not isinstance(cost_replay, CostReplay):
        raise ValueError(f"sac-lag needs a CostReplay, not {type(cost_replay).__name__}")


class LagrangianGroup(SeedGroupBase):
    """S sac-lag agents of one config (seeds may differ), with `learner.MultiSeedAgent`'s
    interface for the learner actor (`learner.actor`): one stacked update for all seeds, each
    seed exactly as alone; the PID multipliers are per seed."""

    def __init__(self, configs: Sequence[AgentConfig]) -> None:
        super().__init__(configs)
        self.agents: list[LagrangianAgent] = [LagrangianAgent(c) for c in self.configs]
        self._stack = StackedLagrangian(self.agents)

    def agent(self, i: int) -> LagrangianAgent:
        """Seed i as a LagrangianAgent (acting, PID, weights, `save_checkpoint`); train it
        via the group."""
        return self.agents[i]

    def update(
        self, task_batches: Sequence[Batch], cost_batches: Sequence[Batch]
    ) -> list[dict[str, float]]:
        """One update of every seed, seed i on task_batches[i] and cost_batches[i]; the
        per-seed metrics."""
        per_seed = self._stack.to_floats(self._stack.update(task_batches, cost_batches))
        return [a._finish_metrics(m) for a, m in zip(self.agents, per_seed, strict=True)]

    def train_on(
        self,
        task_replays: Sequence[TaskReplay] | None,
        risk_replays: Sequence[CostReplay] | None,
        n_updates: int,
        batch_size: int | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> list[dict[str, float]]:
        """n_updates steps, each sampling seed i's task batch, then its cost batch, from its
        own replays with rngs[i] (default: seeded from each seed's config), as
        `LagrangianAgent.train_on`; per-seed mean metrics, read once."""
        if task_replays is None or risk_replays is None:
            raise ValueError("sac-lag trains on a task replay and a cost replay together")
        for name, replays in (("task_replays", task_replays), ("risk_replays", risk_replays)):
            if len(replays) != self.size:
                raise ValueError(f"{len(replays)} {name} for {self.size} seeds")
        for t, r in zip(task_replays, risk_replays, strict=True):
            _check_replays(t, r)
        n = int(n_updates)
        per_seed = self._stack.train_on(
            task_replays, risk_replays, n, batch_size, self._default_rngs(rngs)
        )
        return [
            a._finish_metrics(m) if n else {} for a, m in zip(self.agents, per_seed, strict=True)
        ]

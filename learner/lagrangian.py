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

The update is plain torch autograd with `torch.optim.Adam` (no stacked fast path). The agent
has the interfaces of `learner.Agent` that the rest of the project uses: acting (`act`,
`act_batch`), weights for rollout actors (`get_weights`, `set_weights`; the actor, the cost
critics and the multipliers), the full state for checkpoints under flat names in the same
conventions (``<module>.<param>``, ``optim.<group>.<param>.{step,exp_avg,exp_avg_sq}``,
``counters.*``, ``rng.*``, plus ``lagrange.*``), and `train_on` on the learner's two replays
(the task replay and a `learner.replay.CostReplay`). `make_agent` builds the agent a config
names; `LagrangianGroup` is several seeds of one config for a group learner.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from learner.agent import Agent, _check_tensors, restore_rng
from learner.config import AgentConfig
from learner.networks import ObsView, QNetwork, TanhGaussianPolicy
from learner.optim import adam_state_tensors
from learner.replay import CostReplay, TaskReplay, row_layout

#: Networks in state_dict order, and those a rollout actor needs to act and report its risk.
MODULES = ("actor", "qf1", "qf2", "cost_critics", "qf1_target", "qf2_target", "cost_critics_target")
ACTING_MODULES = ("actor", "cost_critics")
#: PID state (float64 vectors, one entry per constraint) and its counters.
_PID_VECTORS = ("multiplier", "integral", "prev_cost", "window_sum")
_PID_COUNTS = ("window_count", "steps")
_RNG_KEYS = ("rng.act", "rng.learn")
MULTIPLIER_KEY = "lagrange.multiplier"

Batch = Mapping[str, np.ndarray]


def make_agent(config: AgentConfig) -> Agent | LagrangianAgent:
    """The agent `config.algorithm` names: `learner.Agent` (recovery-rl, plain SAC with
    use_recovery=False) or `LagrangianAgent` (sac-lag)."""
    return LagrangianAgent(config) if config.algorithm == "sac-lag" else Agent(config)


class LagrangianAgent:
    """SAC + one cost critic and one PID Lagrange multiplier per constraint (module doc)."""

    def __init__(self, config: AgentConfig) -> None:
        if config.algorithm != "sac-lag":
            raise ValueError(
                f"LagrangianAgent needs algorithm='sac-lag', not {config.algorithm!r} "
                "(learner.make_agent picks the agent a config names)"
            )
        self.config = cfg = config
        self.device = torch.device(cfg.device)
        self.constraints = tuple(cfg.constraints)
        init_seed, act_seed, learn_seed = (
            int(s) for s in np.random.SeedSequence(cfg.seed).generate_state(3, dtype=np.uint64)
        )
        # One normalised view of the observation for every network (the task view): the
        # cost critics judge the task policy's actions on what the task policy sees.
        view = ObsView(cfg.task_obs_idx, cfg.obs_offset, cfg.obs_scale)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            a, h = cfg.act_dim, cfg.hidden
            self.actor = TanhGaussianPolicy(view, a, h)
            self.qf1 = QNetwork(view, a, h)
            self.qf2 = QNetwork(view, a, h)
            self.cost_critics = nn.ModuleDict({k: QNetwork(view, a, h) for k in self.constraints})
        self.qf1_target = copy.deepcopy(self.qf1).requires_grad_(False)
        self.qf2_target = copy.deepcopy(self.qf2).requires_grad_(False)
        self.cost_critics_target = copy.deepcopy(self.cost_critics).requires_grad_(False)
        for qc in (*self.cost_critics.values(), *self.cost_critics_target.values()):
            qc.view = view
        for name in ("qf1", "qf2", "qf1_target", "qf2_target"):
            getattr(self, name).view = view
        self.view = view
        for name in MODULES:
            getattr(self, name).to(self.device)
        self.log_alpha = torch.tensor(
            math.log(cfg.alpha), device=self.device, requires_grad=cfg.autotune_alpha
        )

        def named(*names: str) -> list[tuple[str, torch.Tensor]]:
            return [(f"{n}.{k}", p) for n in names for k, p in getattr(self, n).named_parameters()]

        groups: dict[str, list[tuple[str, torch.Tensor]]] = {
            "actor": named("actor"),
            "critic": named("qf1", "qf2"),
            "cost_critic": named("cost_critics"),
        }
        if cfg.autotune_alpha:
            groups["alpha"] = [("log_alpha", self.log_alpha)]
        self._optim_params = groups
        self.optimizers = {
            name: torch.optim.Adam([p for _, p in params], lr=cfg.lr)
            for name, params in groups.items()
        }

        k = len(self.constraints)
        self._pid = {name: torch.zeros(k, dtype=torch.float64) for name in _PID_VECTORS}
        self._pid_counts = dict.fromkeys(_PID_COUNTS, 0)
        self._act_gen = torch.Generator(device=self.device).manual_seed(act_seed)
        self._learn_gen = torch.Generator(device=self.device).manual_seed(learn_seed)
        self.updates = 0
        self.risk_updates = 0  # no risk-only updates in sac-lag; kept for the shared counters
        self.version = 0  # bumped whenever the acting weights (networks or multipliers) change
        self._layout = row_layout(cfg.obs_dim, cfg.act_dim)
        self._cost_layout = row_layout(cfg.obs_dim, cfg.act_dim, k)

    # -- the multipliers ---------------------------------------------------------------

    @property
    def multipliers(self) -> np.ndarray:
        """lambda_i, one per constraint (in `config.constraints` order)."""
        return self._pid["multiplier"].numpy().copy()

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

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, dict]:
        """Action for one observation (obs_dim,); info as act_batch but scalar."""
        self._obs_tensor(obs, batched=False)
        action, info = self.act_batch(np.asarray(obs)[None], deterministic)
        return action[0], {
            "task_action": info["task_action"][0],
            "recovery": False,
            "risk": float(info["risk"][0]),
        }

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
        metrics = self._update(self._batch(task_batch, "reward"), self._batch(cost_batch, "cost"))
        return self._finish_metrics({k: float(v) for k, v in metrics.items()})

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
        if task_replay is None or risk_replay is None:
            raise ValueError("sac-lag trains on a task replay and a cost replay together")
        if not isinstance(risk_replay, CostReplay):
            raise ValueError(f"sac-lag needs a CostReplay, not {type(risk_replay).__name__}")
        bs = self.config.batch_size if batch_size is None else int(batch_size)
        rng = np.random.default_rng(self.config.seed) if rng is None else rng
        total: dict[str, torch.Tensor] = {}
        n = int(n_updates)
        for _ in range(n):
            task = self._rows(task_replay.sample_rows(bs, rng), self._layout, "reward")
            cost = self._rows(risk_replay.sample_rows(bs, rng), self._cost_layout, "cost")
            for key, value in self._update(task, cost).items():
                total[key] = total[key] + value if key in total else value.double()
        means = {k: v.item() / n for k, v in total.items()} if n else {}
        return self._finish_metrics(means) if n else {}

    def pretrain(self, *args: Any, **kwargs: Any) -> dict[str, float]:
        raise ValueError(
            "sac-lag has no safety critic or recovery policy to pre-train on offline data"
        )

    def update_risk(self, risk_batch: Batch) -> dict[str, float]:
        raise ValueError("sac-lag has no risk-only update (no safety critic)")

    def _update(
        self, task: dict[str, torch.Tensor], cost: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        cfg, gen = self.config, self._learn_gen
        alpha = self.log_alpha.detach().exp()

        # Reward critics (SAC): min of the twin targets, entropy bonus, done = termination.
        with torch.no_grad():
            a2, logp2 = self.actor.sample(task["next_obs"], gen)
            q_next = torch.minimum(
                self.qf1_target(task["next_obs"], a2), self.qf2_target(task["next_obs"], a2)
            )
            y = cfg.reward_scale * task["signal"] + cfg.gamma * (1.0 - task["done"]) * (
                q_next - alpha * logp2
            )
        q1, q2 = self.qf1(task["obs"], task["action"]), self.qf2(task["obs"], task["action"])
        critic_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self._step("critic", critic_loss)

        # Cost critics: one Q per constraint, the task policy's next action, no entropy term.
        with torch.no_grad():
            a2c, _ = self.actor.sample(cost["next_obs"], gen)
            qc_next = self._costs(self.cost_critics_target, cost["next_obs"], a2c)
            yc = cost["signal"] + cfg.gamma_safe * (1.0 - cost["done"]).unsqueeze(1) * qc_next
        qc = self._costs(self.cost_critics, cost["obs"], cost["action"])
        cost_losses = (qc - yc).pow(2).mean(0)
        self._step("cost_critic", cost_losses.sum())

        # Actor: SAC's loss plus the multiplier-weighted cost estimates, normalised.
        lam = self._pid["multiplier"].to(self.device, torch.float32)
        a_pi, logp = self.actor.sample(task["obs"], gen)
        q_pi = torch.minimum(self.qf1(task["obs"], a_pi), self.qf2(task["obs"], a_pi))
        qc_pi = self._costs(self.cost_critics, task["obs"], a_pi)
        actor_loss = (alpha * logp - q_pi + qc_pi @ lam).mean() / (1.0 + lam.sum())
        self._step("actor", actor_loss)

        metrics = {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_mean": q1.detach().mean(),
            "entropy": -logp.detach().mean(),
            "cost_critic_loss": cost_losses.detach().sum(),
        }
        for i, name in enumerate(self.constraints):
            metrics[f"cost_q_{name}"] = qc_pi.detach()[:, i].mean()
        if cfg.autotune_alpha:
            alpha_loss = -(self.log_alpha * (logp.detach() + cfg.target_entropy)).mean()
            self._step("alpha", alpha_loss)
            metrics["alpha_loss"] = alpha_loss.detach()
        metrics["alpha"] = self.log_alpha.detach().exp()

        with torch.no_grad():
            for target, source in (
                (self.qf1_target, self.qf1),
                (self.qf2_target, self.qf2),
                (self.cost_critics_target, self.cost_critics),
            ):
                for t, s in zip(target.parameters(), source.parameters(), strict=True):
                    t.lerp_(s, cfg.tau)
        self.updates += 1
        self.version += 1
        return metrics

    def _step(self, group: str, loss: torch.Tensor) -> None:
        opt = self.optimizers[group]
        params = [p for _, p in self._optim_params[group]]
        # Gradients of this group's parameters only: the other networks are only
        # differentiated through.
        grads = torch.autograd.grad(loss, params)
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        opt.step()
        for p in params:
            p.grad = None

    def _finish_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        metrics.update(self.lagrange_info())
        return metrics

    # -- weights for rollout actors ----------------------------------------------------

    def get_weights(self) -> dict[str, np.ndarray]:
        """Actor, cost critics and multipliers as flat NumPy copies."""
        out = {
            f"{name}.{k}": v.detach().cpu().numpy().copy()
            for name in ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }
        out[MULTIPLIER_KEY] = self.multipliers
        return out

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int | None = None) -> None:
        """Load get_weights() output (exact key set, shapes and dtypes required)."""
        expected = {
            f"{name}.{k}": v
            for name in ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }
        expected[MULTIPLIER_KEY] = self._pid["multiplier"]
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in weights.items()}
        _check_tensors(tensors, expected, what="weights")
        self._check_views(tensors, what="weights")
        for name in ACTING_MODULES:
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)
        self._pid["multiplier"] = tensors[MULTIPLIER_KEY].clone()
        if version is not None:
            self.version = int(version)

    # -- full state for checkpoints ----------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of an exact resume: networks, targets, alpha, Adam moments, counters,
        RNG states and the PID state, under flat names."""
        out: dict[str, torch.Tensor] = {}
        for name in MODULES:
            for k, v in getattr(self, name).state_dict().items():
                out[f"{name}.{k}"] = v.detach().clone()
        out["log_alpha"] = self.log_alpha.detach().clone()
        out.update(adam_state_tensors(self.optimizers, self._optim_params))
        out["counters.updates"] = torch.tensor(self.updates, dtype=torch.int64)
        out["counters.risk_updates"] = torch.tensor(self.risk_updates, dtype=torch.int64)
        out["counters.version"] = torch.tensor(self.version, dtype=torch.int64)
        for name in _PID_VECTORS:
            out[f"lagrange.{name}"] = self._pid[name].clone()
        for name in _PID_COUNTS:
            out[f"lagrange.{name}"] = torch.tensor(self._pid_counts[name], dtype=torch.int64)
        out["rng.act"] = self._act_gen.get_state()
        out["rng.learn"] = self._learn_gen.get_state()
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore state_dict() output; ValueError naming any missing, unexpected or
        mis-shaped tensor before anything changes."""
        expected = self.state_dict()
        _check_tensors(
            {k: v for k, v in state.items() if k not in _RNG_KEYS},
            {k: v for k, v in expected.items() if k not in _RNG_KEYS},
            what="state",
            extra_allowed=_RNG_KEYS,
        )
        missing_rng = [k for k in _RNG_KEYS if k not in state]
        if missing_rng:
            raise ValueError(f"state: missing tensors {missing_rng}")
        self._check_views(state, what="state")
        for name in MODULES:
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for group, params in self._optim_params.items():
            opt = self.optimizers[group]
            for pname, p in params:
                prefix = f"optim.{group}.{pname}."
                step = state[prefix + "step"].detach().to("cpu", torch.float32).clone()
                if float(step) == 0.0:
                    opt.state.pop(p, None)  # an untouched Adam state, as a fresh optimiser's
                    continue
                opt.state[p] = {
                    "step": step,
                    "exp_avg": state[prefix + "exp_avg"].detach().to(p.device).clone(),
                    "exp_avg_sq": state[prefix + "exp_avg_sq"].detach().to(p.device).clone(),
                }
        self.updates = int(state["counters.updates"])
        self.risk_updates = int(state["counters.risk_updates"])
        self.version = int(state["counters.version"])
        for name in _PID_VECTORS:
            self._pid[name] = state[f"lagrange.{name}"].detach().cpu().clone()
        for name in _PID_COUNTS:
            self._pid_counts[name] = int(state[f"lagrange.{name}"])
        restore_rng(
            state,
            {"rng.act": self._act_gen, "rng.learn": self._learn_gen},
            self.config.seed + self.updates,
        )

    # -- helpers -----------------------------------------------------------------------

    def _costs(self, critics: nn.ModuleDict, obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(B, n_constraints): each constraint's critic on (obs, a)."""
        return torch.stack([critics[k](obs, a) for k in self.constraints], dim=1)

    def _weighted_cost(self, obs: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        lam = self._pid["multiplier"].to(self.device, torch.float32)
        return (self._costs(self.cost_critics, obs, a) @ lam) / (1.0 + lam.sum())

    def _check_views(self, tensors: Mapping[str, torch.Tensor], *, what: str) -> None:
        """ValueError unless every observation view in `tensors` is the same (one view)."""
        problems = []
        for buf in ("idx", "offset", "scale"):
            keys = sorted(k for k in tensors if k.endswith(f".view.{buf}"))
            ref = tensors[keys[0]] if keys else None
            for k in keys:
                got = tensors[k]
                if ref is None or got.shape != ref.shape or not torch.equal(got, ref):
                    problems.append(k)
        if problems:
            raise ValueError(
                f"{what}: observation views {problems[:5]} differ; every sac-lag network "
                "reads one view"
            )

    def _obs_tensor(self, obs: np.ndarray, *, batched: bool) -> torch.Tensor:
        arr = np.ascontiguousarray(obs, dtype=np.float32)
        want = (-1, self.config.obs_dim) if batched else (self.config.obs_dim,)
        if arr.ndim != len(want) or arr.shape[-1] != self.config.obs_dim:
            raise ValueError(f"obs has shape {arr.shape}, expected {want}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("obs contains NaN or inf")
        return torch.as_tensor(arr, device=self.device)

    def _action_tensor(self, action: np.ndarray, n: int) -> torch.Tensor:
        a = torch.as_tensor(np.ascontiguousarray(action, np.float32), device=self.device)
        if a.shape != (n, self.config.act_dim):
            raise ValueError(f"action has shape {tuple(a.shape)}, expected {(n, -1)}")
        return a

    def _batch(self, batch: Batch, signal: str) -> dict[str, torch.Tensor]:
        keys = ("obs", "action", signal, "next_obs", "done")
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing}; expected keys {list(keys)}")
        out = {
            ("signal" if k == signal else k): torch.as_tensor(
                np.ascontiguousarray(batch[k], np.float32), device=self.device
            )
            for k in keys
        }
        want = (len(out["obs"]), len(self.constraints)) if signal == "cost" else (len(out["obs"]),)
        if tuple(out["signal"].shape) != want:
            raise ValueError(f"{signal} has shape {tuple(out['signal'].shape)}, expected {want}")
        return out

    def _rows(
        self, rows: np.ndarray, layout: Mapping[str, slice], signal: str
    ) -> dict[str, torch.Tensor]:
        t = torch.from_numpy(rows).to(self.device)
        out = {k: t[:, layout[k]] for k in ("obs", "action", "next_obs")}
        out["signal"] = t[:, layout["signal"]]
        if signal == "reward":
            out["signal"] = out["signal"][:, 0]
        out["done"] = t[:, layout["done"]][:, 0]
        return out


class LagrangianGroup:
    """S sac-lag agents of one config (seeds may differ), with `learner.MultiSeedAgent`'s
    interface for the learner actor (`learner.actor`). The seeds are updated one after
    another, each exactly as alone: there is no stacked update for sac-lag, so a group
    shares a process but not the speed-up of stacking."""

    def __init__(self, configs: list[AgentConfig]) -> None:
        if not configs:
            raise ValueError("LagrangianGroup needs at least one config")
        ref = dataclasses.replace(configs[0], seed=0)
        for i, c in enumerate(configs):
            if dataclasses.replace(c, seed=0) != ref:
                raise ValueError(f"LagrangianGroup: config {i} differs from config 0 beyond seed")
        self.configs = list(configs)
        self.agents = [LagrangianAgent(c) for c in self.configs]

    @property
    def size(self) -> int:
        return len(self.agents)

    def __len__(self) -> int:
        return len(self.agents)

    def agent(self, i: int) -> LagrangianAgent:
        return self.agents[i]

    def train_on(
        self,
        task_replays: list[TaskReplay] | None,
        risk_replays: list[CostReplay] | None,
        n_updates: int,
        batch_size: int | None = None,
        rngs: list[np.random.Generator] | None = None,
    ) -> list[dict[str, float]]:
        """Seed i: `LagrangianAgent.train_on` on its replays with rngs[i]; per-seed means."""
        if task_replays is None or risk_replays is None:
            raise ValueError("sac-lag trains on a task replay and a cost replay together")
        if rngs is None:
            rngs = [np.random.default_rng(c.seed) for c in self.configs]
        return [
            a.train_on(t, r, n_updates, batch_size, g)
            for a, t, r, g in zip(self.agents, task_replays, risk_replays, rngs, strict=True)
        ]

    def state_dict(self, i: int) -> dict[str, torch.Tensor]:
        return self.agents[i].state_dict()

    def load_state_dict(self, i: int, state: Mapping[str, torch.Tensor]) -> None:
        self.agents[i].load_state_dict(state)

    def get_weights(self, i: int) -> dict[str, np.ndarray]:
        return self.agents[i].get_weights()

    def set_weights(
        self, i: int, weights: Mapping[str, np.ndarray], version: int | None = None
    ) -> None:
        self.agents[i].set_weights(weights, version)

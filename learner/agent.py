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
per-network tensors under the same names as ever.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from learner.config import AgentConfig
from learner.memory import keep_freed_memory
from learner.networks import (
    HeadCache,
    MLPCache,
    ObsView,
    QNetwork,
    SafetyCritic,
    TanhGaussianPolicy,
    policy_head,
    policy_head_backward,
    stacked_mlp_backward,
    stacked_mlp_forward,
)
from learner.replay import RiskReplay, TaskReplay, row_layout

# Names of the networks, in state_dict order; the first three are all a rollout actor needs.
ACTING_MODULES = ("actor", "safety_critic", "recovery")
_TARGET_MODULES = ("qf1_target", "qf2_target", "safety_critic_target")
_ADAM_KEYS = ("step", "exp_avg", "exp_avg_sq")


def adam_state_tensors(
    optimizers: Mapping[str, Any], optim_params: Mapping[str, Any]
) -> dict[str, torch.Tensor]:
    """Every Adam moment and step of `optimizers` (``{group: optimiser}``, each with a
    ``state`` keyed by parameter) as ``optim.<group>.<param>.<key>`` tensors. An untouched
    state equals step 0 with zero moments, so all keys are always emitted: the key set then
    depends on the config alone."""
    out: dict[str, torch.Tensor] = {}
    for group, params in optim_params.items():
        state = optimizers[group].state
        for pname, p in params:
            st = state.get(p, {})
            defaults = {
                "step": torch.zeros((), dtype=torch.float32),
                "exp_avg": torch.zeros_like(p),
                "exp_avg_sq": torch.zeros_like(p),
            }
            for key in _ADAM_KEYS:
                out[f"optim.{group}.{pname}.{key}"] = st.get(key, defaults[key]).detach().clone()
    return out


def restore_rng(
    state: Mapping[str, torch.Tensor], gens: Mapping[str, torch.Generator], reseed: int
) -> None:
    """Set each generator (``{state key: generator}``) from `state`; a state saved on another
    device type cannot carry over, so that stream is reseeded with `reseed` (and a warning)
    while everything else is still restored exactly."""
    for key, gen in gens.items():
        try:
            gen.set_state(state[key].cpu())
        except RuntimeError:
            gen.manual_seed(reseed)
            warnings.warn(f"{key}: RNG state from another device type; reseeded", stacklevel=3)


TASK_KEYS = ("obs", "action", "reward", "next_obs", "done")
RISK_KEYS = ("obs", "action", "cost", "next_obs", "done")

# Networks that read the task view and the risk view of the observation.
_TASK_VIEW_NETS = ("actor", "qf1", "qf2", "qf1_target", "qf2_target")
_RISK_VIEW_NETS = ("safety_critic", "safety_critic_target", "recovery")
_VIEW_BUFFERS = ("idx", "offset", "scale")

Batch = Mapping[str, np.ndarray]


class Agent:
    """SAC + safety critic + recovery policy, on one torch device."""

    def __init__(self, config: AgentConfig) -> None:
        if config.algorithm != "recovery-rl":
            raise ValueError(
                f"Agent is the recovery-rl learner, not {config.algorithm!r}; "
                "learner.make_agent builds the agent a config names"
            )
        self.config = cfg = config
        self.device = torch.device(cfg.device)
        # Independent streams for init, acting and learning, so e.g. calling act() more
        # often does not change what an update samples.
        init_seed, act_seed, learn_seed = (
            int(s) for s in np.random.SeedSequence(cfg.seed).generate_state(3, dtype=np.uint64)
        )

        def task_view() -> ObsView:
            return ObsView(cfg.task_obs_idx, cfg.obs_offset, cfg.obs_scale)

        def risk_view() -> ObsView:
            return ObsView(cfg.risk_obs_idx, cfg.obs_offset, cfg.obs_scale)

        # Initialise on CPU from our own seed without touching the caller's global RNG;
        # CPU init also makes the initial weights the same on every device.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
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
        self._share_views(self.actor.view, self.safety_critic.view)
        for name in self._module_names():
            getattr(self, name).to(self.device)

        self.log_alpha = torch.tensor(
            math.log(cfg.alpha), device=self.device, requires_grad=cfg.autotune_alpha
        )

        # Each optimiser remembers its parameters by name, so its state can be saved flat.
        def named(*names: str) -> list[tuple[str, nn.Parameter]]:
            return [(f"{n}.{k}", p) for n in names for k, p in getattr(self, n).named_parameters()]

        groups: dict[str, list[tuple[str, torch.Tensor]]] = {
            "actor": named("actor"),
            "critic": named("qf1", "qf2"),
            "safety_critic": named("safety_critic"),
            "recovery": named("recovery"),
        }
        if cfg.autotune_alpha:
            groups["alpha"] = [("log_alpha", self.log_alpha)]
        self._optim_params = groups

        self._act_gen = torch.Generator(device=self.device).manual_seed(act_seed)
        self._learn_gen = torch.Generator(device=self.device).manual_seed(learn_seed)
        self.updates = 0  # full update() calls
        self.risk_updates = 0  # risk-only update_risk() calls
        self.version = 0  # bumped whenever the acting weights change
        # The training engine; it stacks the parameters and owns the optimisers. A
        # MultiSeedAgent later moves this agent into a larger stack.
        self.optimizers: dict[str, StackedAdam] = {}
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

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, dict]:
        """Action to execute for one observation (obs_dim,); info as act_batch but scalar."""
        self._obs_tensor(obs, batched=False)  # shape check with a single-obs message
        action, info = self.act_batch(np.asarray(obs)[None], deterministic)
        return action[0], {
            "task_action": info["task_action"][0],
            "recovery": bool(info["recovery"][0]),
            "risk": float(info["risk"][0]),
        }

    @torch.no_grad()
    def risk(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q_risk (max over heads) of a batch of (obs, normalised action) pairs, shape (B,)."""
        o = self._obs_tensor(obs, batched=True)
        a = torch.as_tensor(np.ascontiguousarray(action, np.float32), device=self.device)
        if a.shape != (o.shape[0], self.config.act_dim):
            raise ValueError(f"action has shape {tuple(a.shape)}, expected {(o.shape[0], -1)}")
        return self.safety_critic.risk(o, a).cpu().numpy()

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
        mean = _MetricMean()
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

    # -- weights for rollout actors ----------------------------------------------------

    def get_weights(self) -> dict[str, np.ndarray]:
        """Acting networks (actor, safety critic, recovery) as flat NumPy copies."""
        return {
            f"{name}.{k}": v.detach().cpu().numpy().copy()
            for name in ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int | None = None) -> None:
        """Load get_weights() output (exact key set and shapes required)."""
        expected = {
            f"{name}.{k}": v
            for name in ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in weights.items()}
        _check_tensors(tensors, expected, what="weights")
        self._check_views(tensors, what="weights")
        for name in ACTING_MODULES:
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)
        if version is not None:
            self.version = int(version)

    # -- full state for checkpoints ----------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor needed for an exact resume: networks, targets, alpha, optimiser
        moments, counters and RNG states, under flat names."""
        out: dict[str, torch.Tensor] = {}
        for name in self._module_names():
            for k, v in getattr(self, name).state_dict().items():
                out[f"{name}.{k}"] = v.detach().clone()
        out["log_alpha"] = self.log_alpha.detach().clone()
        out.update(adam_state_tensors(self.optimizers, self._optim_params))
        out["counters.updates"] = torch.tensor(self.updates, dtype=torch.int64)
        out["counters.risk_updates"] = torch.tensor(self.risk_updates, dtype=torch.int64)
        out["counters.version"] = torch.tensor(self.version, dtype=torch.int64)
        out["rng.act"] = self._act_gen.get_state()
        out["rng.learn"] = self._learn_gen.get_state()
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore state_dict() output; raises ValueError naming any missing, unexpected
        or mis-shaped tensor before changing anything."""
        expected = self.state_dict()
        # RNG states are device specific (a CUDA state is not a CPU state): not shape-checked.
        rng_keys = ("rng.act", "rng.learn")
        _check_tensors(
            {k: v for k, v in state.items() if k not in rng_keys},
            {k: v for k, v in expected.items() if k not in rng_keys},
            what="state",
            extra_allowed=rng_keys,
        )
        missing_rng = [k for k in rng_keys if k not in state]
        if missing_rng:
            raise ValueError(f"state: missing tensors {missing_rng}")
        self._check_views(state, what="state")
        for opt_name, params in self._optim_params.items():
            steps = {float(state[f"optim.{opt_name}.{pname}.step"]) for pname, _ in params}
            if len(steps) > 1:
                # A group's parameters always step together, and the stacked Adam keeps one
                # counter per group; differing counts cannot come from a real run.
                raise ValueError(f"state: optimiser {opt_name!r} has differing steps {steps}")

        for name in self._module_names():
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for opt_name, params in self._optim_params.items():
            opt = self.optimizers[opt_name]
            for pname, p in params:
                prefix = f"optim.{opt_name}.{pname}."
                opt.load_member(p, {key: state[prefix + key] for key in _ADAM_KEYS})
            opt.refresh()
        self.updates = int(state["counters.updates"])
        self.risk_updates = int(state["counters.risk_updates"])
        self.version = int(state["counters.version"])
        restore_rng(
            state,
            {"rng.act": self._act_gen, "rng.learn": self._learn_gen},
            self.config.seed + self.updates + self.risk_updates,
        )

    # -- helpers -----------------------------------------------------------------------

    def _module_names(self) -> tuple[str, ...]:
        return ("actor", "qf1", "qf2", "safety_critic", "recovery", *_TARGET_MODULES)

    def _share_views(self, task_view: ObsView, risk_view: ObsView) -> None:
        for name in _TASK_VIEW_NETS:
            getattr(self, name).view = task_view
        for name in _RISK_VIEW_NETS:
            getattr(self, name).view = risk_view

    def _check_views(self, tensors: Mapping[str, torch.Tensor], *, what: str) -> None:
        """ValueError unless every view in `tensors` agrees with the others of its kind
        (task or risk), and, inside a multi-seed stack, with the stack's views: each agent
        has one view of each kind, and a stack one for all its seeds."""
        shared = self._stack.size > 1
        problems = []
        roles = ((_TASK_VIEW_NETS, self.actor.view), (_RISK_VIEW_NETS, self.recovery.view))
        for nets, view in roles:
            for buf in _VIEW_BUFFERS:
                keys = [f"{n}.view.{buf}" for n in nets if f"{n}.view.{buf}" in tensors]
                if not keys:
                    continue
                ref = getattr(view, buf) if shared else tensors[keys[0]]
                for k in keys:
                    got = tensors[k]
                    if got.shape != ref.shape or not torch.equal(got.cpu(), ref.cpu()):
                        problems.append(k)
        if problems:
            whose = "the other seeds'" if shared else "the other networks' views of that kind"
            raise ValueError(
                f"{what}: observation views {problems[:5]} differ from {whose}; the task "
                "networks share one view, the risk networks another"
            )

    def _own_stack(self, method: str) -> None:
        if self._stack.size != 1:
            raise RuntimeError(
                f"Agent.{method}: this agent trains inside a MultiSeedAgent; update the group"
            )

    def _obs_tensor(self, obs: np.ndarray, *, batched: bool) -> torch.Tensor:
        arr = np.ascontiguousarray(obs, dtype=np.float32)
        want = (-1, self.config.obs_dim) if batched else (self.config.obs_dim,)
        if arr.ndim != len(want) or arr.shape[-1] != self.config.obs_dim:
            raise ValueError(f"obs has shape {arr.shape}, expected {want}")
        # A NaN observation would silently become a NaN action on the robot.
        if not np.all(np.isfinite(arr)):
            raise ValueError("obs contains NaN or inf")
        return torch.as_tensor(arr, device=self.device)


# -- the training engine ---------------------------------------------------------------


class _Stacked:
    """Same-shape networks (G of them) with their parameters stacked along a leading dim.

    params[l] is layer tensor l: weights (G, out, in), biases (G, out, 1) so that they
    broadcast over the batch as they are; a group of one is kept 2-D, without G, for
    plain matmuls. The modules' own parameters become views of the slices, so module code,
    optimisers and checkpoints keep seeing ordinary per-network tensors while the update
    runs one batched matmul for all G.
    """

    def __init__(self, nets: Sequence[nn.Module]) -> None:
        names = [n for n, _ in nets[0].named_parameters()]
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

    @torch.no_grad()
    def lerp_from(self, source: _Stacked, tau: float) -> None:
        for t, s in zip(self.params, source.params, strict=True):
            t.lerp_(s, tau)


# Networks of each stacked group, per agent, in the order they are stacked (per seed).
_GROUPS: dict[str, Callable[[Agent], tuple[nn.Module, ...]]] = {
    "actor": lambda a: (a.actor.net,),
    "critic": lambda a: (a.qf1.net, a.qf2.net),
    "critic_target": lambda a: (a.qf1_target.net, a.qf2_target.net),
    "safety": lambda a: (a.safety_critic.head1, a.safety_critic.head2),
    "safety_target": lambda a: (a.safety_critic_target.head1, a.safety_critic_target.head2),
    "recovery": lambda a: (a.recovery.net,),
}


class StackedLearner:
    """The update of S agents of one config at once; S = 1 is a lone Agent's update.

    Seeds never interact: each has its own parameters (slices of the stacked tensors), Adam
    state, learning RNG and counters, so a seed's result equals that agent's update alone.
    Batches are packed rows (S, B, row_width) as `RiskReplay.sample_rows` writes them.
    """

    def __init__(self, agents: Sequence[Agent], compile: bool = False) -> None:
        if not agents:
            raise ValueError("StackedLearner needs at least one agent")
        self.agents = list(agents)
        self.size = len(self.agents)
        self.config = cfg = self.agents[0].config
        self.device = self.agents[0].device
        if self.device.type == "cpu":
            keep_freed_memory()
        self.task_view = self.agents[0].actor.view
        self.risk_view = self.agents[0].recovery.view
        for a in self.agents[1:]:
            a._share_views(self.task_view, self.risk_view)
        self.nets = {
            name: _Stacked([m for a in self.agents for m in members(a)])
            for name, members in _GROUPS.items()
        }
        self.log_alpha = torch.stack([a.log_alpha.detach() for a in self.agents])
        for a, view in zip(self.agents, self.log_alpha.unbind(0), strict=True):
            a.log_alpha.data = view

        # The stacked tensors each optimiser steps, and the module parameters they hold.
        stacks = {
            "actor": self.nets["actor"],
            "critic": self.nets["critic"],
            "safety_critic": self.nets["safety"],
            "recovery": self.nets["recovery"],
        }
        optimizers: dict[str, StackedAdam] = {}
        for name in self.agents[0]._optim_params:
            if name == "alpha":
                params = [self.log_alpha]
                members = [[a.log_alpha for a in self.agents]]
            else:
                params, members = stacks[name].params, stacks[name].members
            opt = StackedAdam(params, members, self.size, cfg.lr)
            for a in self.agents:  # an agent that trained before keeps its moments
                old = a.optimizers.get(name)
                for _, p in a._optim_params[name]:
                    if old is not None and p in old.state:
                        opt.load_member(p, old.state[p])
            opt.refresh()
            optimizers[name] = opt
        self.optimizers = optimizers
        for a in self.agents:
            a.optimizers = optimizers
            a._stack = self

        layout = row_layout(cfg.obs_dim, cfg.act_dim)
        self._obs, self._act, self._next_obs = layout["obs"], layout["action"], layout["next_obs"]
        self._signal, self._done = layout["signal"].start, layout["done"].start
        self.row_width = layout["done"].stop
        self._staging: dict[tuple[str, int], np.ndarray] = {}
        self._noise_bufs: dict[tuple[str, int], torch.Tensor] = {}
        self._fns: dict[str, Callable[..., Any]] = dict(_STEPS)
        if compile:
            self.compile()

    def compile(self) -> None:
        """Run the four steps' loss-and-gradient functions through torch.compile.

        Off by default: on the CPU measured (2 cores, torch 2.13) compiled updates ran
        slower than these eager ones, after minutes of compilation on the first update.
        Results agree to float tolerance.
        """
        self._fns = {k: torch.compile(f, fullgraph=True, dynamic=False) for k, f in _STEPS.items()}

    # -- batches -----------------------------------------------------------------------

    def pack(self, role: str, batches: Sequence[Batch]) -> torch.Tensor:
        """Per-seed field dicts -> packed rows on the device, (S, B, row_width)."""
        keys = TASK_KEYS if role == "task" else RISK_KEYS
        if len(batches) != self.size:
            raise ValueError(f"{len(batches)} {role} batches for {self.size} seeds")
        for b in batches:
            missing = [k for k in keys if k not in b]
            if missing:
                raise KeyError(f"batch lacks {missing}; expected keys {list(keys)}")
        n = len(batches[0]["obs"])
        rows = self._stage(role, n)
        cols = (self._obs, self._act, self._signal, self._next_obs, self._done)
        for s, b in enumerate(batches):
            for key, col in zip(keys, cols, strict=True):
                value = np.asarray(b[key], dtype=np.float32)
                rows[s, :, col] = value.reshape(n) if isinstance(col, int) else value
        return self._to_device(rows)

    def sample(
        self,
        role: str,
        replays: Sequence[TaskReplay | RiskReplay],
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
            self._staging[key] = np.zeros((self.size, batch_size, self.row_width), np.float32)
        return self._staging[key]

    def _to_device(self, rows: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(rows).to(self.device, non_blocking=True)

    def _noise(self, role: str, batch_size: int) -> torch.Tensor:
        """Two standard-normal draws (2, S, B, act_dim), each seed from its own stream, in
        the order and shapes of the policies' sample() calls."""
        key = (role, batch_size)
        buf = self._noise_bufs.get(key)
        if buf is None:
            shape = (2, self.size, batch_size, self.config.act_dim)
            buf = self._noise_bufs[key] = torch.empty(shape, device=self.device)
        for j in range(2):
            for s, a in enumerate(self.agents):
                buf[j, s].normal_(generator=a._learn_gen)
        return buf

    # -- the update --------------------------------------------------------------------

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
            rows = task if isinstance(task, torch.Tensor) else self.pack("task", task)
            metrics.update(self._sac_step(rows))
        if risk is not None:
            rows = risk if isinstance(risk, torch.Tensor) else self.pack("risk", risk)
            metrics.update(self._risk_step(rows))
        for a in self.agents:
            if task is not None:
                a.updates += 1
            else:
                a.risk_updates += 1
            a.version += 1
        return metrics

    def train_on(
        self,
        task_replays: Sequence[TaskReplay] | None,
        risk_replays: Sequence[RiskReplay] | None,
        n_updates: int,
        batch_size: int | None,
        rngs: Sequence[np.random.Generator],
    ) -> list[dict[str, float]]:
        """n_updates steps on batches sampled from each seed's replays; per-seed means."""
        bs = self.config.batch_size if batch_size is None else int(batch_size)
        if len(rngs) != self.size:
            raise ValueError(f"{len(rngs)} rngs for {self.size} seeds")
        mean = _MetricMean()
        for _ in range(int(n_updates)):
            # Per seed the task batch is drawn before the risk batch, as update() callers do.
            task = None if task_replays is None else self.sample("task", task_replays, bs, rngs)
            risk = None if risk_replays is None else self.sample("risk", risk_replays, bs, rngs)
            mean.add(self.update(task, risk))
        return mean.result() if n_updates > 0 else [{} for _ in range(self.size)]

    def _sac_step(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg, nets, fn, opt = self.config, self.nets, self._fns, self.optimizers
        act = rows[..., self._act].transpose(1, 2)
        rew, done = rows[..., self._signal], rows[..., self._done]
        x = _feature_major(self.task_view(rows[..., self._obs]))
        x_next = _feature_major(self.task_view(rows[..., self._next_obs]))
        noise = self._noise("task", rows.shape[1])
        alpha = self.log_alpha.exp().unsqueeze(1)

        grads, critic_loss, q_mean = fn["critic"](
            nets["critic"].params,
            nets["critic_target"].params,
            nets["actor"].params,
            x, x_next, act, rew, done, noise[0], alpha, cfg.reward_scale, cfg.gamma,
        )  # fmt: skip
        adam_step([(opt["critic"], grads)])
        # Against the critics just updated, as the sequential SAC update does.
        grads, actor_loss, logp = fn["actor"](
            nets["actor"].params, nets["critic"].params, x, noise[1], alpha
        )
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "q_mean": q_mean,
            "entropy": -logp.mean(1),
        }
        items = [(opt["actor"], grads)]
        if cfg.autotune_alpha:
            shifted = (logp + cfg.target_entropy).mean(1)
            # alpha_loss = -mean(log_alpha * (logp + target)), so its gradient is -shifted.
            # Alpha's step does not depend on the actor's, so one kernel call does both.
            metrics["alpha_loss"] = -self.log_alpha * shifted
            items.append((opt["alpha"], [-shifted]))
        adam_step(items)
        metrics["alpha"] = self.log_alpha.exp()

        nets["critic_target"].lerp_from(nets["critic"], cfg.tau)
        return metrics

    def _risk_step(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg, nets, fn, opt = self.config, self.nets, self._fns, self.optimizers
        act = rows[..., self._act].transpose(1, 2)
        cost, done = rows[..., self._signal], rows[..., self._done]
        x = _feature_major(self.risk_view(rows[..., self._obs]))
        x_next = _feature_major(self.risk_view(rows[..., self._next_obs]))
        task_next = _feature_major(self.task_view(rows[..., self._next_obs]))
        noise = self._noise("risk", rows.shape[1])

        grads, risk_loss, risk_mean, risk_target_mean = fn["safety"](
            nets["safety"].params,
            nets["safety_target"].params,
            nets["actor"].params,
            x, x_next, task_next, act, cost, done, noise[0], cfg.gamma_safe,
        )  # fmt: skip
        adam_step([(opt["safety_critic"], grads)])
        grads, recovery_loss = fn["recovery"](
            nets["recovery"].params, nets["safety"].params, x, noise[1]
        )
        adam_step([(opt["recovery"], grads)])

        nets["safety_target"].lerp_from(nets["safety"], cfg.tau_safe)
        return {
            "risk_loss": risk_loss,
            "risk_mean": risk_mean,
            "risk_target_mean": risk_target_mean,
            "recovery_risk": recovery_loss,
        }

    @staticmethod
    def to_floats(metrics: Mapping[str, torch.Tensor]) -> list[dict[str, float]]:
        """Per-seed dicts of host floats, with one device-to-host transfer for all."""
        values = torch.stack([v.float() for v in metrics.values()]).t().tolist()
        return [dict(zip(metrics, row, strict=True)) for row in values]


# -- the four steps' losses and gradients, as functions of tensors ------------------------
#
# Shapes: S seeds, B samples, feature-major activations (S, features, B); per-seed losses
# (S,); params are a _Stacked's tensors (twins: 2 S members, seed-major). The gradients are
# written out (stacked_mlp_backward, policy_head_backward) rather than taken by autograd:
# the same products, without a graph and its per-operation bookkeeping, which at these
# sizes costs about as much as the matrix products themselves.

_PolicyCache = tuple[MLPCache, HeadCache]


def _feature_major(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(1, 2)


def _policy(
    params: Sequence[torch.Tensor], x: torch.Tensor, noise: torch.Tensor, with_logp: bool
) -> tuple[torch.Tensor, torch.Tensor | None, _PolicyCache]:
    """Action (S, A, B), log-probability (S, B) or None, and the backward's cache; noise
    (S, B, A) is laid out as the policies' sample() draws it."""
    out, cache = stacked_mlp_forward(x, params)
    action, logp, head = policy_head(out, noise.transpose(1, 2), 1, with_logp)
    return action, logp, (cache, head)


def _policy_grads(
    params: Sequence[torch.Tensor],
    cache: _PolicyCache,
    d_action: torch.Tensor,
    d_logp: torch.Tensor | None,
) -> list[torch.Tensor]:
    d_out = policy_head_backward(cache[1], d_action, d_logp, 1)
    grads, _ = stacked_mlp_backward(params, cache[0], d_out, want_dw=True, want_dx=False)
    assert grads is not None
    return grads


def _pair(
    params: Sequence[torch.Tensor], x: torch.Tensor, a: torch.Tensor
) -> tuple[torch.Tensor, MLPCache]:
    """Both twins of every seed on cat(x, a): (S, d, B), (S, A, B) -> (S, 2, B)."""
    inp = torch.cat([x, a], dim=1)
    out, cache = stacked_mlp_forward(inp, params, share=2)
    return out.view(inp.shape[0], 2, inp.shape[2]), cache


def _pair_backward(
    params: Sequence[torch.Tensor], cache: MLPCache, d_out: torch.Tensor, *, want_dw: bool
) -> tuple[list[torch.Tensor] | None, torch.Tensor | None]:
    s, _, b = d_out.shape
    return stacked_mlp_backward(
        params, cache, d_out.reshape(2 * s, 1, b), want_dw=want_dw, want_dx=not want_dw
    )


def _picked(values: torch.Tensor, picked: torch.Tensor, grad: float) -> torch.Tensor:
    """Gradient `grad` of min/max over the twins (dim 1), shared evenly among ties as
    autograd's amin/amax backward shares it."""
    mask = (values == picked.unsqueeze(1)).to(values.dtype)
    return mask * (grad / mask.sum(1, keepdim=True))


def _critic_grads(
    critic: Sequence[torch.Tensor],
    target: Sequence[torch.Tensor],
    actor: Sequence[torch.Tensor],
    x: torch.Tensor,
    x_next: torch.Tensor,
    act: torch.Tensor,
    rew: torch.Tensor,
    done: torch.Tensor,
    noise: torch.Tensor,
    alpha: torch.Tensor,
    reward_scale: float,
    gamma: float,
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Gradients of the twin-critic loss (mse of each twin, summed), the loss and the first
    twin's mean Q."""
    next_a, next_logp, _ = _policy(actor, x_next, noise, with_logp=True)
    assert next_logp is not None
    q_next = _pair(target, x_next, next_a)[0].amin(1)
    # done is termination only, so truncated episodes still bootstrap.
    q_target = reward_scale * rew + gamma * (1.0 - done) * (q_next - alpha * next_logp)
    q, cache = _pair(critic, x, act)
    diff = q - q_target.unsqueeze(1)
    loss = diff.pow(2).mean(2).sum(1)
    grads, _ = _pair_backward(critic, cache, diff * (2.0 / diff.shape[2]), want_dw=True)
    assert grads is not None
    return grads, loss, q[:, 0].mean(1)


def _actor_grads(
    actor: Sequence[torch.Tensor],
    critic: Sequence[torch.Tensor],
    x: torch.Tensor,
    noise: torch.Tensor,
    alpha: torch.Tensor,
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Gradients of the SAC policy loss mean(alpha logp - min of the twins), the loss and
    the log-probabilities; the critics are only differentiated through."""
    a_pi, logp, cache = _policy(actor, x, noise, with_logp=True)
    assert logp is not None
    q, q_cache = _pair(critic, x, a_pi)
    q_min = q.amin(1)
    b = q.shape[2]
    _, dx = _pair_backward(critic, q_cache, _picked(q, q_min, -1.0 / b), want_dw=False)
    assert dx is not None
    d_logp = (alpha / b).expand_as(logp)
    grads = _policy_grads(actor, cache, dx[:, x.shape[1] :], d_logp)
    return grads, (alpha * logp - q_min).mean(1), logp


def _safety_grads(
    safety: Sequence[torch.Tensor],
    target: Sequence[torch.Tensor],
    actor: Sequence[torch.Tensor],
    x: torch.Tensor,
    x_next: torch.Tensor,
    task_next: torch.Tensor,
    act: torch.Tensor,
    cost: torch.Tensor,
    done: torch.Tensor,
    noise: torch.Tensor,
    gamma_safe: float,
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of the twin-head safety loss, the loss, the mean risk estimate and the
    mean target."""
    # a' comes from the TASK policy: Q_risk estimates the risk of following pi_task
    # from s' on, which is what the switch at act time has to judge.
    next_a, _, _ = _policy(actor, task_next, noise, with_logp=False)
    risk_next = _pair(target, x_next, next_a)[0].sigmoid().amax(1)
    # A violation (c = 1) ends the episode, so it contributes exactly 1; a goal
    # termination (done, c = 0) has no future risk; truncation still bootstraps.
    risk_target = cost + (1.0 - cost) * gamma_safe * (1.0 - done) * risk_next
    z, cache = _pair(safety, x, act)
    r = z.sigmoid()
    diff = r - risk_target.unsqueeze(1)
    loss = diff.pow(2).mean(2).sum(1)
    d_z = diff * (2.0 / diff.shape[2]) * r * (1.0 - r)
    grads, _ = _pair_backward(safety, cache, d_z, want_dw=True)
    assert grads is not None
    return grads, loss, r.amax(1).mean(1), risk_target.mean(1)


def _recovery_grads(
    recovery: Sequence[torch.Tensor],
    safety: Sequence[torch.Tensor],
    x: torch.Tensor,
    noise: torch.Tensor,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Gradients of the mean risk (max of the heads) of the recovery policy's actions, and
    that risk; the safety critic is only differentiated through."""
    a_rec, _, cache = _policy(recovery, x, noise, with_logp=False)
    z, z_cache = _pair(safety, x, a_rec)
    r = z.sigmoid()
    r_max = r.amax(1)
    # No entropy term (SAFE_RL.md): the recovery policy only minimises risk.
    d_z = _picked(r, r_max, 1.0 / r.shape[2]) * r * (1.0 - r)
    _, dx = _pair_backward(safety, z_cache, d_z, want_dw=False)
    assert dx is not None
    grads = _policy_grads(recovery, cache, dx[:, x.shape[1] :], None)
    return grads, r_max.mean(1)


_STEPS = {
    "critic": _critic_grads,
    "actor": _actor_grads,
    "safety": _safety_grads,
    "recovery": _recovery_grads,
}


class _MetricMean:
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


def _one(batch: Batch | None) -> list[Batch] | None:
    return None if batch is None else [batch]


_FUSED_ADAM = getattr(torch, "_fused_adam_", None)


class StackedAdam:
    """torch.optim.Adam's update (defaults betas, eps; no weight decay) on stacked tensors.

    Each stacked tensor holds G = S * M member parameters, M per seed, seed-major. The
    moments are stacked the same way, and each seed has one step counter for the whole
    group, since a group's parameters always step together. `state` maps every member
    parameter to views {"step", "exp_avg", "exp_avg_sq"}, the per-parameter layout of
    torch.optim.Adam, so checkpoints keep that format. The update is torch's fused Adam
    kernel on the few stacked tensors (one call for all seeds), which costs far less than
    a call over hundreds of small per-member tensors; without that kernel, plain tensor
    operations compute the same update.
    """

    betas = (0.9, 0.999)
    eps = 1e-8

    def __init__(
        self,
        params: Sequence[torch.Tensor],
        members: Sequence[Sequence[torch.Tensor]],
        seeds: int,
        lr: float,
    ) -> None:
        self.params = list(params)
        self.lr = float(lr)
        self.seeds = seeds
        dev = self.params[0].device
        self.fused = _FUSED_ADAM is not None and dev.type in ("cpu", "cuda")
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in params]
        self.exp_avg_sq = [torch.zeros_like(m) for m in self.exp_avg]
        self.steps = torch.zeros(seeds, dtype=torch.float32, device=dev)
        self.per_seed = [len(ps) // seeds for ps in members]
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        for m, v, ps in zip(self.exp_avg, self.exp_avg_sq, members, strict=True):
            shape = (len(ps), *ps[0].shape)
            per_seed = len(ps) // seeds
            for g, (p, mg, vg) in enumerate(
                zip(ps, m.view(shape).unbind(0), v.view(shape).unbind(0), strict=True)
            ):
                self.state[p] = {"step": self.steps[g // per_seed], "exp_avg": mg, "exp_avg_sq": vg}
        self.uniform = True  # all seeds at the same step: one kernel call covers them

    @torch.no_grad()
    def load_member(self, p: torch.Tensor, st: Mapping[str, torch.Tensor]) -> None:
        """Copy one member parameter's Adam state in (call refresh() when done)."""
        cur = self.state[p]
        for key in ("step", "exp_avg", "exp_avg_sq"):
            cur[key].copy_(st[key].detach())

    def refresh(self) -> None:
        self.uniform = bool(torch.all(self.steps == self.steps[0]))

    def seed_slices(self) -> list[tuple[list[torch.Tensor], torch.Tensor, slice]]:
        """Per seed: (views of params, its step, member slice); used when steps differ."""
        out = []
        for s in range(self.seeds):
            views = [
                p[s * n : (s + 1) * n] for p, n in zip(self.params, self.per_seed, strict=True)
            ]
            out.append((views, self.steps[s], s))
        return out


@torch.no_grad()
def adam_step(items: Sequence[tuple[StackedAdam, list[torch.Tensor]]]) -> None:
    """One Adam step of each (optimiser, gradients of its stacked tensors), in one fused
    kernel call when every optimiser allows it."""
    for opt, _ in items:
        opt.steps.add_(1)
    if not all(opt.fused for opt, _ in items):
        for opt, grads in items:
            _adam_math(opt, grads)
        return
    ps: list[torch.Tensor] = []
    gs: list[torch.Tensor] = []
    ms: list[torch.Tensor] = []
    vs: list[torch.Tensor] = []
    steps: list[torch.Tensor] = []
    for opt, grads in items:
        # The fused kernel needs contiguous gradients (autograd's are, here).
        grads = [g if g.is_contiguous() else g.contiguous() for g in grads]
        if opt.uniform:
            ps += opt.params
            gs += grads
            ms += opt.exp_avg
            vs += opt.exp_avg_sq
            steps += [opt.steps[0]] * len(opt.params)
            continue
        for views, step, s in opt.seed_slices():
            for p, g, m, v, n in zip(
                views, grads, opt.exp_avg, opt.exp_avg_sq, opt.per_seed, strict=True
            ):
                sl = slice(s * n, (s + 1) * n)
                ps.append(p)
                gs.append(g[sl])
                ms.append(m[sl])
                vs.append(v[sl])
                steps.append(step)
    opt0 = items[0][0]
    _FUSED_ADAM(
        ps, gs, ms, vs, [], steps,
        lr=opt0.lr, beta1=opt0.betas[0], beta2=opt0.betas[1], weight_decay=0.0,
        eps=opt0.eps, amsgrad=False, maximize=False,
    )  # fmt: skip


def _adam_math(opt: StackedAdam, grads: Sequence[torch.Tensor]) -> None:
    """The fused kernel's update in plain tensor operations (steps already incremented)."""
    beta1, beta2 = opt.betas
    for p, g, m, v, n in zip(
        opt.params, grads, opt.exp_avg, opt.exp_avg_sq, opt.per_seed, strict=True
    ):
        # Per-member bias corrections from each member's seed step, shaped to broadcast.
        step = opt.steps.repeat_interleave(n).view(-1, *([1] * (p.dim() - 1)))
        bc1 = 1 - beta1**step
        bc2_sqrt = (1 - beta2**step).sqrt()
        m.lerp_(g, 1 - beta1)
        v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
        denom = (v.sqrt() / bc2_sqrt).add_(opt.eps)
        p.sub_(m / denom * (opt.lr / bc1))


def _check_tensors(
    got: Mapping[str, torch.Tensor],
    expected: Mapping[str, torch.Tensor],
    *,
    what: str,
    extra_allowed: tuple[str, ...] = (),
) -> None:
    """ValueError listing missing, unexpected, mis-shaped or mistyped entries."""
    problems = []
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected) - set(extra_allowed))
    if missing:
        problems.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    if unexpected:
        problems.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
    for k in sorted(set(expected) & set(got)):
        g, e = got[k], expected[k]
        if tuple(g.shape) != tuple(e.shape):
            problems.append(f"{k}: shape {tuple(g.shape)}, expected {tuple(e.shape)}")
        elif g.dtype != e.dtype:
            problems.append(f"{k}: dtype {g.dtype}, expected {e.dtype}")
    if problems:
        shown = "; ".join(problems[:8])
        more = f" (+{len(problems) - 8} more)" if len(problems) > 8 else ""
        raise ValueError(f"{what} does not match the agent's config: {shown}{more}")

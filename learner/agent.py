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
hand-written gradients `learner.gradients`, its optimiser `learner.optim`; this module keeps
re-exporting their names that callers import from here.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Iterable, Mapping

import numpy as np
import torch
from torch import nn

from learner.config import AgentConfig
from learner.networks import ObsView, QNetwork, SafetyCritic, TanhGaussianPolicy
from learner.optim import ADAM_KEYS, StackedAdam, adam_state_tensors, adam_step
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


# Networks that read the task view and the risk view of the observation.
_TASK_VIEW_NETS = ("actor", "qf1", "qf2", "qf1_target", "qf2_target")
_RISK_VIEW_NETS = ("safety_critic", "safety_critic_target", "recovery")
_VIEW_BUFFERS = ("idx", "offset", "scale")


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
                opt.load_member(p, {key: state[prefix + key] for key in ADAM_KEYS})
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


def _one(batch: Batch | None) -> list[Batch] | None:
    return None if batch is None else [batch]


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

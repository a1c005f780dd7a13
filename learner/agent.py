"""Recovery RL agent: SAC task policy + safety critic + recovery policy (SAFE_RL.md).

Acting:   a_task ~ pi_task(s); if Q_risk(s_risk, a_task) > eps_risk execute pi_rec(s_risk).
          The recovery policy acts with its mode tanh(mean): recovery is the escape from a
          risky region, and exploration noise there only adds risk. It is trained on
          reparameterised samples, so its std still shrinks where Q_risk is sharp.
Learning: one `update` trains the SAC critics, actor and alpha on a task batch, then the
          safety critic and recovery policy on a risk batch.

The networks always take the full observation; each picks and normalises its own view.
Everything that crosses a process boundary (weights for rollout actors, state for
checkpoints) is a flat dict of arrays or tensors, never a pickle.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from learner.config import AgentConfig
from learner.networks import ObsView, QNetwork, SafetyCritic, TanhGaussianPolicy
from learner.replay import RiskReplay

# Names of the networks, in state_dict order; the first three are all a rollout actor needs.
ACTING_MODULES = ("actor", "safety_critic", "recovery")
_TARGET_MODULES = ("qf1_target", "qf2_target", "safety_critic_target")
_ADAM_KEYS = ("step", "exp_avg", "exp_avg_sq")

TASK_KEYS = ("obs", "action", "reward", "next_obs", "done")
RISK_KEYS = ("obs", "action", "cost", "next_obs", "done")


@contextmanager
def _frozen(*modules: nn.Module) -> Iterator[None]:
    """Skip parameter gradients of `modules` (they are only differentiated through)."""
    params = [p for m in modules for p in m.parameters()]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


@torch.no_grad()
def _polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)


class Agent:
    """SAC + safety critic + recovery policy, on one torch device."""

    def __init__(self, config: AgentConfig) -> None:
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
        self.optimizers: dict[str, torch.optim.Adam] = {
            k: torch.optim.Adam([p for _, p in v], lr=cfg.lr) for k, v in groups.items()
        }

        self._act_gen = torch.Generator(device=self.device).manual_seed(act_seed)
        self._learn_gen = torch.Generator(device=self.device).manual_seed(learn_seed)
        self.updates = 0  # full update() calls
        self.risk_updates = 0  # risk-only update_risk() calls
        self.version = 0  # bumped whenever the acting weights change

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

    def update(
        self, task_batch: Mapping[str, np.ndarray], risk_batch: Mapping[str, np.ndarray] | None
    ) -> dict[str, float]:
        """One full step: SAC critics, actor, alpha; then safety critic and recovery policy.

        task_batch has TASK_KEYS, risk_batch RISK_KEYS (as the replays sample them).
        risk_batch=None skips the safety part (plain SAC without risk data).
        """
        metrics = self._sac_step(self._batch_tensors(task_batch, TASK_KEYS))
        if risk_batch is not None:
            metrics.update(self._risk_step(self._batch_tensors(risk_batch, RISK_KEYS)))
        self.updates += 1
        self.version += 1
        return self._to_floats(metrics)

    def update_risk(self, risk_batch: Mapping[str, np.ndarray]) -> dict[str, float]:
        """Safety critic + recovery policy only (offline pre-training)."""
        metrics = self._risk_step(self._batch_tensors(risk_batch, RISK_KEYS))
        self.risk_updates += 1
        self.version += 1
        return self._to_floats(metrics)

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
        batch_size = self.config.batch_size if batch_size is None else batch_size
        rng = np.random.default_rng(self.config.seed) if rng is None else rng
        metrics: dict[str, float] = {}
        for i in range(1, n_updates + 1):
            metrics = self.update_risk(risk_replay.sample(batch_size, rng))
            if progress is not None:
                progress(i, metrics)
        return metrics

    def _sac_step(self, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.config
        obs, act, rew, next_obs, done = (b[k] for k in TASK_KEYS)
        alpha = self.log_alpha.detach().exp()

        with torch.no_grad():
            next_a, next_logp = self.actor.sample(next_obs, self._learn_gen)
            q_next = torch.minimum(
                self.qf1_target(next_obs, next_a), self.qf2_target(next_obs, next_a)
            )
            # done is termination only, so truncated episodes still bootstrap.
            q_target = cfg.reward_scale * rew + cfg.gamma * (1.0 - done) * (
                q_next - alpha * next_logp
            )
        q1, q2 = self.qf1(obs, act), self.qf2(obs, act)
        critic_loss = F.mse_loss(q1, q_target) + F.mse_loss(q2, q_target)
        self._step("critic", critic_loss)

        with _frozen(self.qf1, self.qf2):
            a_pi, logp = self.actor.sample(obs, self._learn_gen)
            q_pi = torch.minimum(self.qf1(obs, a_pi), self.qf2(obs, a_pi))
            actor_loss = (alpha * logp - q_pi).mean()
        self._step("actor", actor_loss)

        metrics = {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_mean": q1.detach().mean(),
            "entropy": -logp.detach().mean(),
        }
        if cfg.autotune_alpha:
            alpha_loss = -(self.log_alpha * (logp.detach() + cfg.target_entropy)).mean()
            self._step("alpha", alpha_loss)
            metrics["alpha_loss"] = alpha_loss.detach()
        metrics["alpha"] = self.log_alpha.detach().exp()

        _polyak(self.qf1_target, self.qf1, cfg.tau)
        _polyak(self.qf2_target, self.qf2, cfg.tau)
        return metrics

    def _risk_step(self, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.config
        obs, act, cost, next_obs, done = (b[k] for k in RISK_KEYS)

        with torch.no_grad():
            # a' comes from the TASK policy: Q_risk estimates the risk of following pi_task
            # from s' on, which is what the switch at act time has to judge.
            next_a, _ = self.actor.sample(next_obs, self._learn_gen)
            risk_next = self.safety_critic_target.risk(next_obs, next_a)
            # A violation (c = 1) ends the episode, so it contributes exactly 1; a goal
            # termination (done, c = 0) has no future risk; truncation still bootstraps.
            risk_target = cost + (1.0 - cost) * cfg.gamma_safe * (1.0 - done) * risk_next
        r1, r2 = self.safety_critic(obs, act)
        risk_loss = F.mse_loss(r1, risk_target) + F.mse_loss(r2, risk_target)
        self._step("safety_critic", risk_loss)

        with _frozen(self.safety_critic):
            a_rec, _ = self.recovery.sample(obs, self._learn_gen)
            # No entropy term (SAFE_RL.md): the recovery policy only minimises risk.
            recovery_loss = self.safety_critic.risk(obs, a_rec).mean()
        self._step("recovery", recovery_loss)

        _polyak(self.safety_critic_target, self.safety_critic, cfg.tau_safe)
        return {
            "risk_loss": risk_loss.detach(),
            "risk_mean": torch.maximum(r1, r2).detach().mean(),
            "risk_target_mean": risk_target.mean(),
            "recovery_risk": recovery_loss.detach(),
        }

    def _step(self, name: str, loss: torch.Tensor) -> None:
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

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
        for opt_name, params in self._optim_params.items():
            state = self.optimizers[opt_name].state
            for pname, p in params:
                st = state.get(p, {})
                # An untouched Adam state equals step 0 with zero moments, so always emit
                # all keys: the key set then depends on the config alone.
                defaults = {
                    "step": torch.zeros((), dtype=torch.float32),
                    "exp_avg": torch.zeros_like(p),
                    "exp_avg_sq": torch.zeros_like(p),
                }
                for key in _ADAM_KEYS:
                    out[f"optim.{opt_name}.{pname}.{key}"] = st.get(key, defaults[key]).clone()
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

        for name in self._module_names():
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for opt_name, params in self._optim_params.items():
            opt = self.optimizers[opt_name]
            opt_state = {
                i: {key: state[f"optim.{opt_name}.{pname}.{key}"].clone() for key in _ADAM_KEYS}
                for i, (pname, _) in enumerate(params)
            }
            opt.load_state_dict(
                {"state": opt_state, "param_groups": opt.state_dict()["param_groups"]}
            )
        self.updates = int(state["counters.updates"])
        self.risk_updates = int(state["counters.risk_updates"])
        self.version = int(state["counters.version"])
        for key, gen in (("rng.act", self._act_gen), ("rng.learn", self._learn_gen)):
            try:
                gen.set_state(state[key].cpu())
            except RuntimeError:
                # Saved on another device type: the stream cannot carry over, so reseed
                # deterministically; everything else is still restored exactly.
                gen.manual_seed(self.config.seed + self.updates + self.risk_updates)
                warnings.warn(f"{key}: RNG state from another device type; reseeded", stacklevel=2)

    # -- helpers -----------------------------------------------------------------------

    def _module_names(self) -> tuple[str, ...]:
        return ("actor", "qf1", "qf2", "safety_critic", "recovery", *_TARGET_MODULES)

    def _obs_tensor(self, obs: np.ndarray, *, batched: bool) -> torch.Tensor:
        arr = np.ascontiguousarray(obs, dtype=np.float32)
        want = (-1, self.config.obs_dim) if batched else (self.config.obs_dim,)
        if arr.ndim != len(want) or arr.shape[-1] != self.config.obs_dim:
            raise ValueError(f"obs has shape {arr.shape}, expected {want}")
        # A NaN observation would silently become a NaN action on the robot.
        if not np.all(np.isfinite(arr)):
            raise ValueError("obs contains NaN or inf")
        return torch.as_tensor(arr, device=self.device)

    def _batch_tensors(
        self, batch: Mapping[str, np.ndarray], keys: tuple[str, ...]
    ) -> dict[str, torch.Tensor]:
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing}; expected keys {list(keys)}")
        out = {
            # ascontiguousarray: torch cannot view NumPy arrays with negative strides.
            k: torch.as_tensor(np.ascontiguousarray(batch[k], np.float32), device=self.device)
            for k in keys
        }
        for k in (keys[2], "done"):  # reward/cost and done: one scalar per transition
            out[k] = out[k].reshape(-1)
        return out

    @staticmethod
    def _to_floats(metrics: dict[str, torch.Tensor]) -> dict[str, float]:
        # One device-to-host transfer for all metrics instead of one sync per .item().
        values = torch.stack([v.float() for v in metrics.values()]).tolist()
        return dict(zip(metrics, values, strict=True))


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

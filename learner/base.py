"""What every learner's agent and seed group share, written once.

`AgentBase` is one seed's agent on one torch device: its config and device, the three RNG
streams (initialisation, acting, learning) drawn from the config's seed, the counters, the
observation and action checks, `act`, the acting weights (`get_weights` / `set_weights`) and
the flat state of a checkpoint (`state_dict` / `load_state_dict`). A learner's agent
(`learner.agent.Agent`, `learner.lagrangian.LagrangianAgent`) subclasses it: it names its
networks, builds them, its optimiser groups and its stacked engine (`learner.stacked`), and
adds what is its own (acting, the update's entry points, e.g. the PID multipliers).

`SeedGroupBase` is S seeds of one config trained by one stacked engine, in the per-seed formats
of the lone agent (`learner.multi.MultiSeedAgent`, `learner.lagrangian.LagrangianGroup`).

State layout (the names a checkpoint holds): ``<module>.<param>`` for every network in
`AgentBase.MODULES`, ``log_alpha``, ``optim.<group>.<param>.{step,exp_avg,exp_avg_sq}``,
``counters.{updates,risk_updates,version}``, the subclass's own entries, ``rng.{act,learn}``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from learner.config import AgentConfig
from learner.networks import ObsView
from learner.optim import ADAM_KEYS, StackedAdam, adam_state_tensors
from learner.precision import PrecisionChoice
from learner.stacked import StackEngine

RNG_KEYS = ("rng.act", "rng.learn")
_VIEW_BUFFERS = ("idx", "offset", "scale")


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


def check_tensors(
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


class AgentBase:
    """One seed's agent, on one torch device: the parts every learner shares (module doc).

    A subclass sets the class attributes, builds its networks inside `_seeded_init()`, sets
    `log_alpha` (`_initial_log_alpha`), `_optim_params` and `_stack`, and implements
    `_view_roles`; the hooks `_extra_state` / `_load_extra_state` and `_extra_weights` /
    `_load_extra_weights` carry what else its state and its acting weights hold.
    """

    #: The `AgentConfig.algorithm` this agent implements.
    ALGORITHM: ClassVar[str]
    #: The group class that trains several seeds of it (named in errors).
    GROUP: ClassVar[str]
    #: Networks in state_dict order, and those a rollout actor needs to act.
    MODULES: ClassVar[tuple[str, ...]]
    ACTING_MODULES: ClassVar[tuple[str, ...]]
    #: Which networks share an observation view, in words (for the views' error message).
    VIEW_RULE: ClassVar[str]

    log_alpha: torch.Tensor
    _optim_params: dict[str, list[tuple[str, torch.Tensor]]]
    _stack: StackEngine  # the stacked engine training this agent

    def __init__(self, config: AgentConfig) -> None:
        name = type(self).__name__
        if config.algorithm != self.ALGORITHM:
            raise ValueError(
                f"{name} is the {self.ALGORITHM} learner, not {config.algorithm!r}; "
                "learner.make_agent builds the agent a config names"
            )
        self.config = config
        self.device = torch.device(config.device)
        # Independent streams for init, acting and learning, so e.g. calling act() more
        # often does not change what an update samples.
        init_seed, act_seed, learn_seed = (
            int(s) for s in np.random.SeedSequence(config.seed).generate_state(3, dtype=np.uint64)
        )
        self._init_seed = init_seed
        self._act_gen = torch.Generator(device=self.device).manual_seed(act_seed)
        self._learn_gen = torch.Generator(device=self.device).manual_seed(learn_seed)
        self.updates = 0  # full update() calls
        self.risk_updates = 0  # risk-only update_risk() calls
        self.version = 0  # bumped whenever the acting weights change
        self.optimizers: dict[str, StackedAdam] = {}

    @contextlib.contextmanager
    def _seeded_init(self) -> Iterator[None]:
        """Build networks in here: on CPU from this seed's init stream, without touching the
        caller's global RNG; CPU init also makes the initial weights the same on every
        device."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self._init_seed)
            yield

    def _initial_log_alpha(self) -> torch.Tensor:
        cfg = self.config
        return torch.tensor(
            math.log(cfg.alpha), device=self.device, requires_grad=cfg.autotune_alpha
        )

    def _named_parameters(self, *modules: str) -> list[tuple[str, torch.Tensor]]:
        """(flat state name, parameter) of the named networks: an optimiser group, which
        remembers its parameters by name so that its state can be saved flat."""
        return [(f"{n}.{k}", p) for n in modules for k, p in getattr(self, n).named_parameters()]

    # -- the acting stream -------------------------------------------------------------

    @property
    def act_generator(self) -> torch.Generator:
        """The acting RNG stream (the policy's sampling noise in `act`); a rollout actor
        saves and restores its state for an exact resume."""
        return self._act_gen

    # -- acting ------------------------------------------------------------------------

    def act_batch(
        self, obs: np.ndarray, deterministic: bool = False
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        raise NotImplementedError

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, dict]:
        """Action to execute for one observation (obs_dim,); info as act_batch but scalar."""
        self._obs_tensor(obs, batched=False)  # shape check with a single-obs message
        action, info = self.act_batch(np.asarray(obs)[None], deterministic)
        return action[0], {
            "task_action": info["task_action"][0],
            "recovery": bool(info["recovery"][0]),
            "risk": float(info["risk"][0]),
        }

    def _obs_tensor(self, obs: np.ndarray, *, batched: bool) -> torch.Tensor:
        arr = np.ascontiguousarray(obs, dtype=np.float32)
        want = (-1, self.config.obs_dim) if batched else (self.config.obs_dim,)
        if arr.ndim != len(want) or arr.shape[-1] != self.config.obs_dim:
            raise ValueError(f"obs has shape {arr.shape}, expected {want}")
        # A NaN observation would silently become a NaN action on the robot.
        if not np.all(np.isfinite(arr)):
            raise ValueError("obs contains NaN or inf")
        return torch.as_tensor(arr, device=self.device)

    def _action_tensor(self, action: np.ndarray, n: int) -> torch.Tensor:
        a = torch.as_tensor(np.ascontiguousarray(action, np.float32), device=self.device)
        if a.shape != (n, self.config.act_dim):
            raise ValueError(f"action has shape {tuple(a.shape)}, expected {(n, -1)}")
        return a

    # -- weights for rollout actors ----------------------------------------------------

    def get_weights(self) -> dict[str, np.ndarray]:
        """The acting networks (and the subclass's extra acting state) as flat NumPy copies."""
        out = {
            f"{name}.{k}": v.detach().cpu().numpy().copy()
            for name in self.ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }
        out.update({k: v.detach().cpu().numpy().copy() for k, v in self._extra_weights().items()})
        return out

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int | None = None) -> None:
        """Load get_weights() output (exact key set, shapes and dtypes required)."""
        expected = {
            f"{name}.{k}": v
            for name in self.ACTING_MODULES
            for k, v in getattr(self, name).state_dict().items()
        }
        expected.update(self._extra_weights())
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in weights.items()}
        check_tensors(tensors, expected, what="weights")
        self._check_views(tensors, what="weights")
        self._load_modules(tensors, self.ACTING_MODULES)
        self._load_extra_weights(tensors)
        if version is not None:
            self.version = int(version)

    def _extra_weights(self) -> dict[str, torch.Tensor]:
        """Acting state beyond the acting networks, under its flat names."""
        return {}

    def _load_extra_weights(self, tensors: Mapping[str, torch.Tensor]) -> None:
        """Take `_extra_weights`' entries from checked weights."""

    # -- full state for checkpoints ----------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor needed for an exact resume: networks, targets, alpha, optimiser
        moments, counters, the subclass's own state and RNG states, under flat names."""
        out: dict[str, torch.Tensor] = {}
        for name in self.MODULES:
            for k, v in getattr(self, name).state_dict().items():
                out[f"{name}.{k}"] = v.detach().clone()
        out["log_alpha"] = self.log_alpha.detach().clone()
        out.update(adam_state_tensors(self.optimizers, self._optim_params))
        out["counters.updates"] = torch.tensor(self.updates, dtype=torch.int64)
        out["counters.risk_updates"] = torch.tensor(self.risk_updates, dtype=torch.int64)
        out["counters.version"] = torch.tensor(self.version, dtype=torch.int64)
        out.update(self._extra_state())
        out["rng.act"] = self._act_gen.get_state()
        out["rng.learn"] = self._learn_gen.get_state()
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore state_dict() output; raises ValueError naming any missing, unexpected
        or mis-shaped tensor before changing anything."""
        expected = self.state_dict()
        # RNG states are device specific (a CUDA state is not a CPU state): not shape-checked.
        check_tensors(
            {k: v for k, v in state.items() if k not in RNG_KEYS},
            {k: v for k, v in expected.items() if k not in RNG_KEYS},
            what="state",
            extra_allowed=RNG_KEYS,
        )
        missing_rng = [k for k in RNG_KEYS if k not in state]
        if missing_rng:
            raise ValueError(f"state: missing tensors {missing_rng}")
        self._check_views(state, what="state")
        for opt_name, params in self._optim_params.items():
            steps = {float(state[f"optim.{opt_name}.{pname}.step"]) for pname, _ in params}
            if len(steps) > 1:
                # A group's parameters always step together, and the stacked Adam keeps one
                # counter per group; differing counts cannot come from a real run.
                raise ValueError(f"state: optimiser {opt_name!r} has differing steps {steps}")

        self._load_modules(state, self.MODULES)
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
        self._load_extra_state(state)
        restore_rng(
            state,
            {"rng.act": self._act_gen, "rng.learn": self._learn_gen},
            self.config.seed + self.updates + self.risk_updates,
        )

    def _extra_state(self) -> dict[str, torch.Tensor]:
        """The subclass's own state entries (between the counters and the RNG states)."""
        return {}

    def _load_extra_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Take `_extra_state`'s entries from a checked state."""

    def _load_modules(self, tensors: Mapping[str, torch.Tensor], names: Sequence[str]) -> None:
        for name in names:
            prefix = f"{name}."
            sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            getattr(self, name).load_state_dict(sub)

    # -- observation views -------------------------------------------------------------

    def _view_roles(self) -> list[tuple[tuple[str, ...], ObsView]]:
        """Per kind of view: the (dotted) names of the networks that read it, and the view."""
        raise NotImplementedError

    def _views(self) -> list[ObsView]:
        return [view for _, view in self._view_roles()]

    def _share_views(self, views: Sequence[ObsView]) -> None:
        """Make every network of each role read `views[role]` (one object per kind)."""
        for (names, _), view in zip(self._view_roles(), views, strict=True):
            for name in names:
                self._network(name).view = view

    def _network(self, name: str) -> nn.Module:
        """The network a dotted name (``cost_critics.force``) names."""
        head, _, rest = name.partition(".")
        module: nn.Module = getattr(self, head)
        return module.get_submodule(rest) if rest else module

    def _check_views(self, tensors: Mapping[str, torch.Tensor], *, what: str) -> None:
        """ValueError unless every view in `tensors` agrees with the others of its kind,
        and, inside a multi-seed stack, with the stack's views: each agent has one view of
        each kind, and a stack one for all its seeds."""
        shared = self._stack.size > 1
        problems = []
        for nets, view in self._view_roles():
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
                f"{what}: observation views {problems[:5]} differ from {whose}; {self.VIEW_RULE}"
            )

    # -- the stack ---------------------------------------------------------------------

    @property
    def precision(self) -> PrecisionChoice:
        """What this agent's update runs in (`learner.precision`)."""
        return self._stack.precision

    def _own_stack(self, method: str) -> None:
        if self._stack.size != 1:
            raise RuntimeError(
                f"{type(self).__name__}.{method}: this agent trains inside a {self.GROUP}; "
                "update the group"
            )


class SeedGroupBase:
    """S agents of one config (seeds may differ, nothing else), trained by one stacked
    engine; seed i reads and writes exactly its lone agent's formats.

    A subclass builds `agents` (with `_agents`) and its engine, `_stack`.
    """

    agents: Sequence[AgentBase]
    _stack: StackEngine

    def __init__(self, configs: Sequence[AgentConfig]) -> None:
        configs = list(configs)
        name = type(self).__name__
        if not configs:
            raise ValueError(f"{name} needs at least one config")
        ref = dataclasses.replace(configs[0], seed=0)
        for i, c in enumerate(configs):
            if dataclasses.replace(c, seed=0) != ref:
                diff = [
                    f.name
                    for f in dataclasses.fields(c)
                    if f.name != "seed" and getattr(c, f.name) != getattr(configs[0], f.name)
                ]
                raise ValueError(
                    f"{name}: config {i} differs from config 0 in {diff}; only the seed may differ"
                )
        self.configs = configs

    def __len__(self) -> int:
        return len(self.agents)

    @property
    def size(self) -> int:
        return len(self.agents)

    @property
    def device(self) -> torch.device:
        return self._stack.device

    @property
    def precision(self) -> PrecisionChoice:
        """What the group's update runs in (`learner.precision`)."""
        return self._stack.precision

    def agent(self, i: int) -> AgentBase:
        """Seed i as its lone agent (acting, weights, `save_checkpoint`); train it via the
        group."""
        return self.agents[i]

    def _default_rngs(
        self, rngs: Sequence[np.random.Generator] | None
    ) -> Sequence[np.random.Generator]:
        return [np.random.default_rng(c.seed) for c in self.configs] if rngs is None else rngs

    # -- per-seed formats ------------------------------------------------------------------

    def state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """Seed i's full state, exactly its lone agent's `state_dict()`."""
        return self.agents[i].state_dict()

    def load_state_dict(self, i: int, state: Mapping[str, torch.Tensor]) -> None:
        """Put a lone agent's `state_dict()` (from a group or a lone agent) into seed i.

        The group shares one observation normalisation; a state with another raises
        ValueError, as any mismatch does, before anything changes.
        """
        self.agents[i].load_state_dict(state)

    def get_weights(self, i: int) -> dict[str, np.ndarray]:
        """Seed i's acting weights, exactly its lone agent's `get_weights()`."""
        return self.agents[i].get_weights()

    def set_weights(
        self, i: int, weights: Mapping[str, np.ndarray], version: int | None = None
    ) -> None:
        self.agents[i].set_weights(weights, version)

    def counters(self) -> list[dict[str, int]]:
        return [
            {"updates": a.updates, "risk_updates": a.risk_updates, "version": a.version}
            for a in self.agents
        ]

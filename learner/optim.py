"""Adam on stacked parameters: the optimiser of the stacked learner (`learner.stacked`).

`StackedAdam` keeps torch.optim.Adam's moments for tensors that stack many member parameters
(the same network across seeds, twin networks), and `adam_step` steps several of them in one
call of torch's fused Adam kernel. `adam_state_tensors` flattens optimiser state into the
``optim.<group>.<param>.<key>`` tensors of a checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

#: The per-parameter Adam state, as torch.optim.Adam names it.
ADAM_KEYS = ("step", "exp_avg", "exp_avg_sq")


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
            for key in ADAM_KEYS:
                out[f"optim.{group}.{pname}.{key}"] = st.get(key, defaults[key]).detach().clone()
    return out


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
        for key in ADAM_KEYS:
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

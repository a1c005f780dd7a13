"""The update steps' losses and gradients, as functions of tensors.

Shapes: S seeds, B samples, feature-major activations (S, features, B); per-seed losses
(S,); params are a `learner.stacked._Stacked`'s tensors (twins: 2 S members, seed-major; a
sac-lag agent's K cost critics: K S members, seed-major).
The gradients are written out (stacked_mlp_backward, policy_head_backward) rather than taken
by autograd: the same products, without a graph and its per-operation bookkeeping, which at
these sizes costs about as much as the matrix products themselves.

`STEPS` names Recovery RL's four steps (critic, actor, safety, recovery) for
`learner.stacked.StackedLearner`, `LAGRANGIAN_STEPS` SAC-Lagrangian's three (critic,
cost_critic, actor) for `learner.stacked_lagrangian.StackedLagrangian`; the engines run them,
and may run them through torch.compile.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from learner.networks import (
    HeadCache,
    MLPCache,
    policy_head,
    policy_head_backward,
    stacked_mlp_backward,
    stacked_mlp_forward,
)

_PolicyCache = tuple[MLPCache, HeadCache]


def feature_major(x: torch.Tensor) -> torch.Tensor:
    """(S, B, features) -> (S, features, B), as a view."""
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


def _members(
    params: Sequence[torch.Tensor], x: torch.Tensor, a: torch.Tensor, m: int
) -> tuple[torch.Tensor, MLPCache]:
    """All m members of every seed on cat(x, a): (S, d, B), (S, A, B) -> (S, m, B)."""
    inp = torch.cat([x, a], dim=1)
    out, cache = stacked_mlp_forward(inp, params, share=m)
    return out.view(inp.shape[0], m, inp.shape[2]), cache


def _members_backward(
    params: Sequence[torch.Tensor], cache: MLPCache, d_out: torch.Tensor, *, want_dw: bool
) -> tuple[list[torch.Tensor] | None, torch.Tensor | None]:
    """`_members`' backward from d_out (S, m, B); dx sums over the members."""
    s, m, b = d_out.shape
    return stacked_mlp_backward(
        params, cache, d_out.reshape(m * s, 1, b), want_dw=want_dw, want_dx=not want_dw
    )


def _pair(
    params: Sequence[torch.Tensor], x: torch.Tensor, a: torch.Tensor
) -> tuple[torch.Tensor, MLPCache]:
    """Both twins of every seed on cat(x, a): (S, d, B), (S, A, B) -> (S, 2, B)."""
    return _members(params, x, a, 2)


def _pair_backward(
    params: Sequence[torch.Tensor], cache: MLPCache, d_out: torch.Tensor, *, want_dw: bool
) -> tuple[list[torch.Tensor] | None, torch.Tensor | None]:
    return _members_backward(params, cache, d_out, want_dw=want_dw)


def _picked(values: torch.Tensor, picked: torch.Tensor, grad: float) -> torch.Tensor:
    """Gradient `grad` of min/max over the twins (dim 1), shared evenly among ties as
    autograd's amin/amax backward shares it."""
    mask = (values == picked.unsqueeze(1)).to(values.dtype)
    return mask * (grad / mask.sum(1, keepdim=True))


def critic_grads(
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


def actor_grads(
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


def safety_grads(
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


def recovery_grads(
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


def cost_critic_grads(
    cost: Sequence[torch.Tensor],
    target: Sequence[torch.Tensor],
    actor: Sequence[torch.Tensor],
    x: torch.Tensor,
    x_next: torch.Tensor,
    act: torch.Tensor,
    cost_signal: torch.Tensor,
    done: torch.Tensor,
    noise: torch.Tensor,
    gamma_safe: float,
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Gradients of the cost critics' loss (each constraint's mse, summed) and that loss;
    cost_signal (S, K, B) holds each constraint's per-step cost."""
    k = cost_signal.shape[1]
    # The task policy's next action and no entropy term: Q_c_i estimates the cost of
    # following pi from s' on.
    next_a, _, _ = _policy(actor, x_next, noise, with_logp=False)
    qc_next = _members(target, x_next, next_a, k)[0]
    # done is termination only, so truncated episodes still bootstrap.
    qc_target = cost_signal + gamma_safe * (1.0 - done).unsqueeze(1) * qc_next
    qc, cache = _members(cost, x, act, k)
    diff = qc - qc_target
    loss = diff.pow(2).mean(2).sum(1)
    grads, _ = _members_backward(cost, cache, diff * (2.0 / diff.shape[2]), want_dw=True)
    assert grads is not None
    return grads, loss


def lagrangian_actor_grads(
    actor: Sequence[torch.Tensor],
    critic: Sequence[torch.Tensor],
    cost: Sequence[torch.Tensor],
    x: torch.Tensor,
    noise: torch.Tensor,
    alpha: torch.Tensor,
    lam: torch.Tensor,
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of the SAC-Lagrangian policy loss

        mean(alpha logp - min of the twins + sum_i lam_i Q_c_i) / (1 + sum_i lam_i),

    the loss, the log-probabilities and the cost critics' estimates (S, K, B) of the policy's
    actions; lam (S, K) are the multipliers. The critics are only differentiated through."""
    a_pi, logp, cache = _policy(actor, x, noise, with_logp=True)
    assert logp is not None
    q, q_cache = _pair(critic, x, a_pi)
    q_min = q.amin(1)
    qc, qc_cache = _members(cost, x, a_pi, lam.shape[1])
    b = q.shape[2]
    norm = 1.0 / (1.0 + lam.sum(1, keepdim=True))  # (S, 1)
    d_q = _picked(q, q_min, -1.0 / b) * norm.unsqueeze(2)
    _, dx = _pair_backward(critic, q_cache, d_q, want_dw=False)
    d_qc = (lam * (norm / b)).unsqueeze(2).expand_as(qc)
    _, dx_cost = _members_backward(cost, qc_cache, d_qc, want_dw=False)
    assert dx is not None and dx_cost is not None
    d = x.shape[1]
    d_logp = (alpha * (norm / b)).expand_as(logp)
    grads = _policy_grads(actor, cache, dx[:, d:] + dx_cost[:, d:], d_logp)
    weighted = (lam.unsqueeze(2) * qc).sum(1)
    loss = (alpha * logp - q_min + weighted).mean(1) / (1.0 + lam.sum(1))
    return grads, loss, logp, qc


STEPS = {
    "critic": critic_grads,
    "actor": actor_grads,
    "safety": safety_grads,
    "recovery": recovery_grads,
}

LAGRANGIAN_STEPS = {
    "critic": critic_grads,
    "cost_critic": cost_critic_grads,
    "actor": lagrangian_actor_grads,
}

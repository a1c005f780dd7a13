"""Networks: tanh-Gaussian policies, the SAC Q-critic and the two-headed safety critic.

Every network takes the FULL observation and picks its own view (task state or risk state)
through an `ObsView`, which also normalises it. Index and normalisation are buffers, so a
checkpoint or a weight message carries them and a deployed policy cannot be fed the wrong
scaling. Actions are normalised to [-1, 1] throughout.

The modules serve acting and checkpoints. Training runs the same networks through
`stacked_mlp`, which evaluates G networks of one shape with batched matmuls on weights
stacked along a leading dimension (twin critics, twin safety heads, several seeds).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

# Range of the policies' log standard deviation; the upper end keeps the pre-tanh Gaussian from
# spreading so far that tanh saturates, the lower end keeps log-probabilities finite.
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_LOG_2 = math.log(2.0)


class ObsView(nn.Module):
    """Selects observation entries and normalises them as (obs - offset) / scale."""

    idx: torch.Tensor
    offset: torch.Tensor
    scale: torch.Tensor

    def __init__(self, idx: Sequence[int], offset: Sequence[float], scale: Sequence[float]) -> None:
        super().__init__()
        self.register_buffer("idx", torch.tensor(list(idx), dtype=torch.int64))
        self.register_buffer("offset", torch.tensor([offset[i] for i in idx], dtype=torch.float32))
        self.register_buffer("scale", torch.tensor([scale[i] for i in idx], dtype=torch.float32))

    @property
    def dim(self) -> int:
        return int(self.idx.numel())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs.index_select(-1, self.idx) - self.offset) / self.scale


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two hidden ReLU layers, linear output."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, out_dim),
    )


def stacked_linear(
    w: torch.Tensor, b: torch.Tensor, x: torch.Tensor, relu: bool = False
) -> torch.Tensor:
    """w (G, out, in) @ x (G, in, B) + b (G, out, 1) -> (G, out, B), ReLU'd if `relu`.

    A single network may come 2-D, w (out, in) and b (out, 1): then the result is 2-D
    (out, B), as a plain 2-D product, which runs faster than a batched one of one on CPU.
    """
    if w.dim() == 2 and x.dim() == 3:
        x = x.squeeze(0)
    if relu and _ADD_RELU is not None and w.device.type == "cpu" and not _records(w, b, x):
        # The product alone, then bias and ReLU in one pass: this skips the copy of the
        # broadcast bias into the output that the GEMM with bias would first make. (The
        # fused kernel has no autograd formula, hence only where nothing is recorded.)
        return _ADD_RELU(torch.mm(w, x) if w.dim() == 2 else torch.bmm(w, x), b)
    y = torch.addmm(b, w, x) if w.dim() == 2 else torch.baddbmm(b, w, x)
    # In place: the backward needs the activations, never the pre-activations.
    return y.relu_() if relu else y


# Fused in-place relu(x + y) of ATen's CPU backend, where this torch has it.
_ADD_RELU = getattr(torch.ops.aten, "_add_relu_", None)


def _records(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def stacked_mlp(x: torch.Tensor, params: Sequence[torch.Tensor], share: int = 1) -> torch.Tensor:
    """G independent `mlp`s at once, feature-major: x (G // share, in, B) -> (G, out, B).

    params: (w0, b0, w1, b1, w2, b2) with weights (G, out, in) and biases (G, out, 1): the
    nn.Linear layout stacked along G (a member's slice is its module parameter), biases with
    a trailing 1 so that they broadcast over the batch; for G = 1 they may be 2-D (no G).
    Feature-major activations make every product W @ X, so the weight gradient dY @ X^T
    comes out contiguous in that same layout.

    share: consecutive members that read the same input (twins): their first layers then
    run as one product with share * hidden output rows, without copying the input.
    """
    return stacked_mlp_forward(x, params, share)[0]


MLPCache = tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor | None]


def stacked_mlp_forward(
    x: torch.Tensor, params: Sequence[torch.Tensor], share: int = 1
) -> tuple[torch.Tensor, MLPCache]:
    """`stacked_mlp` and what `stacked_mlp_backward` needs: (input, h1, h2, share, h1 in the
    low precision or None).

    params may carry a seventh tensor, the hidden weight w1 in a low precision (bf16, see
    `learner.precision`): then the hidden layer's product runs on low-precision operands
    (fp32 accumulation, the result rounded once), and so do its two backward products.
    """
    w0, b0, w1, b1, w2, b2 = params[:6]
    w1_low = params[6] if len(params) > 6 else None
    g = 1 if w0.dim() == 2 else w0.shape[0]
    hidden = w0.shape[-2]
    w0, b0 = _first_layer(w0, b0, g, share)
    if w0.dim() == 2 and x.dim() == 3:
        x = x.squeeze(0)
    h1 = stacked_linear(w0, b0, x, relu=True)
    h1v = _hidden_view(h1, g, hidden, share)
    h1_low = None
    if w1_low is None:
        h2 = stacked_linear(w1, b1, h1v, relu=True)
    else:
        h1_low = h1v.to(w1_low.dtype)
        # Back to fp32, then bias and ReLU in one pass: a mixed-precision add (bf16 + fp32)
        # would cost four times as long on CPU. The fused kernel has no autograd formula, as
        # in stacked_linear.
        z2 = _mm(w1_low, h1_low).float()
        fused = _ADD_RELU is not None and z2.device.type == "cpu" and not _records(z2, b1)
        h2 = _ADD_RELU(z2, b1) if fused else torch.relu(z2 + b1)
    out = stacked_linear(w2, b2, h2)
    return (out if out.dim() == 3 else out.unsqueeze(0)), (x, h1, h2, share, h1_low)


def stacked_mlp_backward(
    params: Sequence[torch.Tensor],
    cache: MLPCache,
    d_out: torch.Tensor,
    *,
    want_dw: bool,
    want_dx: bool,
) -> tuple[list[torch.Tensor] | None, torch.Tensor | None]:
    """Gradients of a `stacked_mlp_forward` pass given d_out = dLoss/dout (G, out, B).

    Returns (gradients of the six parameter tensors in their shapes, fp32, or None unless
    want_dw; dLoss/dx (G // share, in, B), or None unless want_dx). Only the products asked
    for run: a pass trained on data needs no dx, one through frozen weights no dw. With a
    low-precision w1 in params (as the forward pass had), the hidden layer's two backward
    products run in that precision.
    """
    w0, b0, w1, _, w2, _ = params[:6]
    w1_low = params[6] if len(params) > 6 else None
    x, h1, h2, share, h1_low = cache
    g = 1 if w0.dim() == 2 else w0.shape[0]
    hidden = w0.shape[-2]
    w0g, _ = _first_layer(w0, b0, g, share)
    if w2.dim() == 2:
        d_out = d_out.squeeze(0)
    h1v = _hidden_view(h1, g, hidden, share)
    w2t = w2.transpose(-1, -2)
    # With one output feature (the critics) this product is an outer one (K = 1), which a
    # broadcast multiply computes faster than a GEMM.
    dz2 = _relu_backward(w2t * d_out if w2.shape[-2] == 1 else _mm(w2t, d_out), h2)
    if w1_low is None:
        dz1 = _mm(w1.transpose(-1, -2), dz2)
        dz2_low = None
    else:
        dz2_low = dz2.to(w1_low.dtype)
        dz1 = _mm(w1_low.transpose(-1, -2), dz2_low).float()
    dz1 = _relu_backward(dz1.view(h1.shape), h1)
    grads = None
    if want_dw:
        if dz2_low is None or h1_low is None:
            dw1 = _mm(dz2, h1v.transpose(-1, -2))
        else:
            dw1 = _mm(dz2_low, h1_low.transpose(-1, -2)).float()
        grads = [
            _mm(dz1, x.transpose(-1, -2)).view(w0.shape),
            dz1.sum(-1, keepdim=True).view(b0.shape),
            dw1,
            dz2.sum(-1, keepdim=True),
            _mm(d_out, h2.transpose(-1, -2)),
            d_out.sum(-1, keepdim=True),
        ]
    dx = None
    if want_dx:
        dx = _mm(w0g.transpose(-1, -2), dz1)
        dx = dx if dx.dim() == 3 else dx.unsqueeze(0)
    return grads, dx


def _first_layer(
    w0: torch.Tensor, b0: torch.Tensor, g: int, share: int
) -> tuple[torch.Tensor, torch.Tensor]:
    if share == 1:
        return w0, b0
    # One product per shared input; 2-D when there is a single input.
    lead = () if g == share else (g // share,)
    return w0.view(*lead, share * w0.shape[-2], w0.shape[-1]), b0.view(*lead, -1, 1)


def _hidden_view(h1: torch.Tensor, g: int, hidden: int, share: int) -> torch.Tensor:
    return h1.view(g, hidden, -1) if share > 1 else h1


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.mm(a, b) if a.dim() == 2 else torch.bmm(a, b)


def _relu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """grad where the ReLU passed (out > 0), else 0, as autograd's ReLU backward; written
    into `grad`, a fresh product the caller no longer needs (no new allocation to fill)."""
    return torch.ops.aten.threshold_backward.grad_input(grad, out, 0.0, grad_input=grad)


_HALF_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)


def gaussian_params(out: torch.Tensor, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and log-std of the pre-tanh Gaussian from a policy network's raw output, whose
    `dim` holds the 2 * act_dim features."""
    mean, raw_log_std = out.chunk(2, dim=dim)
    return mean, _log_std(torch.tanh(raw_log_std))


def _log_std(tanh_raw: torch.Tensor) -> torch.Tensor:
    # Smooth squash into [LOG_STD_MIN, LOG_STD_MAX] instead of a hard clamp, so the
    # gradient does not die when the std hits a bound.
    return (tanh_raw * _HALF_RANGE).add_(LOG_STD_MIN + _HALF_RANGE)


def squashed_sample(
    mean: torch.Tensor,
    log_std: torch.Tensor,
    noise: torch.Tensor,
    dim: int = -1,
    with_logp: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """tanh(mean + std * noise) and its log-probability (tanh change of variables applied),
    summed over the action features in `dim`; None for it unless with_logp."""
    u = torch.addcmul(mean, log_std.exp(), noise)
    action = torch.tanh(u)
    return action, _squashed_logp(u, log_std, noise, dim) if with_logp else None


def _squashed_logp(
    u: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor, dim: int
) -> torch.Tensor:
    # log N(noise) - log(1 - tanh(u)^2) per feature, with log(1 - tanh(u)^2) written as
    # 2 (log 2 - u - softplus(-2u)): exact and stable for large |u|, where 1 - tanh(u)^2
    # underflows to zero. The constants are summed once per sample.
    gauss = -0.5 * noise.pow(2) - log_std
    per_feature = torch.add(gauss, u + F.softplus(-2.0 * u), alpha=2.0)
    const = u.shape[dim] * (0.5 * math.log(2 * math.pi) + 2.0 * _LOG_2)
    return per_feature.sum(dim) - const


HeadCache = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def policy_head(
    out: torch.Tensor, noise: torch.Tensor, dim: int, with_logp: bool
) -> tuple[torch.Tensor, torch.Tensor | None, HeadCache]:
    """`gaussian_params` + `squashed_sample` on a raw output, keeping what
    `policy_head_backward` needs."""
    mean, raw_log_std = out.chunk(2, dim=dim)
    tanh_raw = torch.tanh(raw_log_std)
    log_std = _log_std(tanh_raw)
    std = log_std.exp()
    u = torch.addcmul(mean, std, noise)
    action = torch.tanh(u)
    logp = _squashed_logp(u, log_std, noise, dim) if with_logp else None
    return action, logp, (tanh_raw, std, noise, action)


def policy_head_backward(
    cache: HeadCache, d_action: torch.Tensor, d_logp: torch.Tensor | None, dim: int
) -> torch.Tensor:
    """dLoss/d(raw output) from dLoss/d(action) and dLoss/d(logp) (logp summed over dim)."""
    tanh_raw, std, noise, action = cache
    # d action / du = 1 - tanh(u)^2; d logp / du = 2 tanh(u) (the derivative of
    # 2 (u + softplus(-2u))); d u / d log_std = std * noise; d logp / d log_std = -1.
    d_u = d_action * (1.0 - action * action)
    if d_logp is not None:
        d_logp = d_logp.unsqueeze(dim)
        d_u = torch.addcmul(d_u, action, d_logp, value=2.0)
    d_log_std = d_u * std * noise
    if d_logp is not None:
        d_log_std = d_log_std - d_logp
    d_raw = d_log_std * (_HALF_RANGE * (1.0 - tanh_raw * tanh_raw))
    return torch.cat([d_u, d_raw], dim=dim)


class TanhGaussianPolicy(nn.Module):
    """Gaussian in pre-squash space, squashed by tanh into [-1, 1]^act_dim."""

    def __init__(self, view: ObsView, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.view = view
        self.act_dim = act_dim
        # One output layer for mean and log-std: they share everything but the last weights.
        self.net = mlp(view.dim, hidden, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std of the pre-tanh Gaussian."""
        return gaussian_params(self.net(self.view(obs)))

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample and its log-probability (tanh change of variables applied)."""
        mean, log_std = self(obs)
        # Explicit noise so the caller's generator (not the global RNG) makes runs reproducible.
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        action, logp = squashed_sample(mean, log_std, noise)
        assert logp is not None
        return action, logp

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(mean)."""
        mean, _ = self(obs)
        return torch.tanh(mean)


class QNetwork(nn.Module):
    """Q(s, a) on the network's observation view; returns shape (batch,)."""

    def __init__(self, view: ObsView, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.view = view
        self.net = mlp(view.dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.view(obs), action], dim=-1)).squeeze(-1)


class SafetyCritic(nn.Module):
    """Q_risk(s_risk, a): two independent heads, each a probability in (0, 1).

    The risk estimate is the max of the heads: the pessimistic choice for a quantity we
    want to keep low, mirroring the min in SAC's reward critic.
    """

    def __init__(self, view: ObsView, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.view = view
        self.head1 = mlp(view.dim + act_dim, hidden, 1)
        self.head2 = mlp(view.dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.view(obs), action], dim=-1)
        return (
            torch.sigmoid(self.head1(x)).squeeze(-1),
            torch.sigmoid(self.head2(x)).squeeze(-1),
        )

    def risk(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """max of the two heads, shape (batch,)."""
        q1, q2 = self(obs, action)
        return torch.maximum(q1, q2)

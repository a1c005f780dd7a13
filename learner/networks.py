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


def stacked_mlp(x: torch.Tensor, params: Sequence[torch.Tensor]) -> torch.Tensor:
    """G independent `mlp`s at once, feature-major: x (G, in, B) -> (G, out, B).

    params: (w0, b0, w1, b1, w2, b2) with weights (G, out, in) and biases (G, out, 1): the
    nn.Linear layout stacked along G (a member's slice is its module parameter), biases with
    a trailing 1 so that they broadcast over the batch.
    Feature-major activations make every product W @ X, so autograd's weight gradient
    dY @ X^T comes out contiguous in that same layout (no copies before the optimiser).
    """
    w0, b0, w1, b1, w2, b2 = params
    # The ReLUs may run in place: baddbmm's backward needs its inputs, not its output.
    h = torch.baddbmm(b0, w0, x).relu_()
    h = torch.baddbmm(b1, w1, h).relu_()
    return torch.baddbmm(b2, w2, h)


def gaussian_params(out: torch.Tensor, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and log-std of the pre-tanh Gaussian from a policy network's raw output, whose
    `dim` holds the 2 * act_dim features."""
    mean, raw_log_std = out.chunk(2, dim=dim)
    # Smooth squash into [LOG_STD_MIN, LOG_STD_MAX] instead of a hard clamp, so the
    # gradient does not die when the std hits a bound.
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw_log_std) + 1)
    return mean, log_std


def squashed_sample(
    mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor, dim: int = -1
) -> tuple[torch.Tensor, torch.Tensor]:
    """tanh(mean + std * noise) and its log-probability (tanh change of variables applied),
    summed over the action features in `dim`."""
    u = mean + log_std.exp() * noise
    action = torch.tanh(u)
    gauss_logp = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    # log(1 - tanh(u)^2) written as 2 (log 2 - u - softplus(-2u)): exact and stable for
    # large |u|, where 1 - tanh(u)^2 underflows to zero.
    log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
    return action, (gauss_logp - log_det).sum(dim)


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
        return squashed_sample(mean, log_std, noise)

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

"""Stacked networks: the batched forward and the hand-written backward against autograd."""

from __future__ import annotations

import pytest
import torch

from learner.networks import mlp, stacked_mlp, stacked_mlp_backward, stacked_mlp_forward


def _params(g: int, n_in: int, hidden: int, n_out: int, two_d: bool) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(g * 100 + n_out)
    shapes = [(hidden, n_in), (hidden, 1), (hidden, hidden), (hidden, 1)]
    shapes += [(n_out, hidden), (n_out, 1)]
    lead = () if two_d else (g,)
    return [torch.randn(*lead, *s, generator=gen) * 0.3 for s in shapes]


@pytest.mark.parametrize(
    ("g", "share", "two_d"),
    [(1, 1, True), (1, 1, False), (2, 2, False), (6, 2, False), (3, 1, False)],
)
@pytest.mark.parametrize("want_dx", [True, False])
def test_backward_matches_autograd(g: int, share: int, two_d: bool, want_dx: bool) -> None:
    n_in, hidden, n_out, b = 7, 16, 3, 11
    params = _params(g, n_in, hidden, n_out, two_d)
    x = torch.randn(g // share, n_in, b, generator=torch.Generator().manual_seed(1))
    d_out = torch.randn(g, n_out, b, generator=torch.Generator().manual_seed(2))

    leaves = [p.clone().requires_grad_(True) for p in params]
    x_leaf = x.clone().requires_grad_(True)
    out_ref = stacked_mlp(x_leaf, leaves, share)
    ref = torch.autograd.grad(out_ref, [*leaves, x_leaf], d_out)

    with torch.no_grad():
        out, cache = stacked_mlp_forward(x, params, share)
        grads, dx = stacked_mlp_backward(params, cache, d_out, want_dw=True, want_dx=want_dx)
    torch.testing.assert_close(out, out_ref.detach())
    assert grads is not None
    for got, want, p in zip(grads, ref[:6], params, strict=True):
        assert got.shape == p.shape and got.is_contiguous()
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    if want_dx:
        assert dx is not None
        torch.testing.assert_close(dx, ref[6], rtol=1e-5, atol=1e-6)
    else:
        assert dx is None


def test_stacked_members_are_the_module_networks() -> None:
    torch.manual_seed(0)
    nets = [mlp(5, 8, 2) for _ in range(4)]
    params = [
        torch.stack([n.get_parameter(k).detach() for n in nets])
        for k in ("0.weight", "0.bias", "2.weight", "2.bias", "4.weight", "4.bias")
    ]
    params = [p if p.dim() == 3 else p.unsqueeze(-1) for p in params]
    x = torch.randn(2, 6, 5)  # twins (share=2): members 2 s and 2 s + 1 read input s
    out = stacked_mlp(x.transpose(1, 2), params, share=2)
    for m, net in enumerate(nets):
        torch.testing.assert_close(out[m].t(), net(x[m // 2]), rtol=1e-5, atol=1e-6)

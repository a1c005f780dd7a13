"""The bf16 update (learner.precision): its gradients and a few hundred of its updates against
fp32's, a seed in a bf16 group against that seed alone, checkpoints across modes, and how a
requested precision resolves."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learner import Agent, AgentConfig, MultiSeedAgent, RiskReplay, TaskReplay
from learner import precision as prec
from learner.networks import stacked_mlp_backward, stacked_mlp_forward

CFG = AgentConfig(hidden=64, batch_size=64)


def _replays(cfg: AgentConfig, seed: int, n: int = 2000) -> tuple[TaskReplay, RiskReplay]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, cfg.obs_dim)).astype(np.float32)
    nxt = (obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(n, cfg.act_dim)).astype(np.float32)
    cost = (rng.random(n) < 0.05).astype(np.float32)
    # A reward that depends on the state and the action, so the critics have something to fit.
    reward = (obs[:, 0] - action[:, 0] ** 2).astype(np.float32)
    task = TaskReplay(cfg.obs_dim, cfg.act_dim, n)
    risk = RiskReplay(cfg.obs_dim, cfg.act_dim, n, cfg.violation_fraction)
    task.add_batch({"obs": obs, "action": action, "reward": reward, "next_obs": nxt, "done": cost})
    risk.add_batch({"obs": obs, "action": action, "cost": cost, "next_obs": nxt, "done": cost})
    return task, risk


def _flat(agent: Agent) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in agent.actor.parameters()])


def _trained(precision: str, updates: int, seed: int = 0) -> tuple[Agent, dict[str, float]]:
    cfg = dataclasses.replace(CFG, precision=precision, seed=seed)
    agent = Agent(cfg)
    task, risk = _replays(cfg, seed)
    metrics = agent.train_on(task, risk, updates, rng=np.random.default_rng(seed))
    return agent, metrics


def test_bf16_gradients_of_one_pass_are_close_to_fp32() -> None:
    gen = torch.Generator().manual_seed(0)
    g, d_in, h, b = 2, 13, 256, 256
    params = [
        torch.randn(g, h, d_in, generator=gen) / d_in**0.5,
        torch.randn(g, h, 1, generator=gen) * 0.1,
        torch.randn(g, h, h, generator=gen) / h**0.5,
        torch.randn(g, h, 1, generator=gen) * 0.1,
        torch.randn(g, 1, h, generator=gen) / h**0.5,
        torch.randn(g, 1, 1, generator=gen) * 0.1,
    ]
    x = torch.randn(g, d_in, b, generator=gen)
    d_out = torch.randn(g, 1, b, generator=gen) / b
    out32, cache32 = stacked_mlp_forward(x, params)
    grads32, dx32 = stacked_mlp_backward(params, cache32, d_out, want_dw=True, want_dx=True)
    low = [*params, params[2].bfloat16()]
    out16, cache16 = stacked_mlp_forward(x, low)
    grads16, dx16 = stacked_mlp_backward(low, cache16, d_out, want_dw=True, want_dx=True)
    assert grads32 is not None and grads16 is not None and dx32 is not None and dx16 is not None
    assert out16.dtype == torch.float32 and all(gr.dtype == torch.float32 for gr in grads16)

    def rel(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).norm() / b.norm())

    # bf16 keeps 8 significant bits: a rounding of 2^-9 relative per operand, which the
    # products' sums average down to about 0.3 % here.
    assert 0 < rel(out16, out32) < 1e-2
    # The gradients differ more: a hidden unit whose pre-activation the rounding moves across
    # zero (about 0.1 % of them) passes its whole gradient in one pass and none in the other,
    # which alone makes a few percent; a wrong product or a lost term would make 100 %.
    for g16, g32 in zip(grads16, grads32, strict=True):
        assert rel(g16, g32) < 0.1
    assert rel(grads16[2], grads32[2]) > 0  # the hidden weight's gradient ran in bf16
    assert rel(dx16, dx32) < 0.1
    cos = torch.nn.functional.cosine_similarity(grads16[2].flatten(), grads32[2].flatten(), 0)
    assert cos > 0.995


def test_bf16_training_stays_close_to_fp32() -> None:
    """300 updates of the full Recovery RL step from one seed and the same batches: the bf16
    run's actor stays within a few percent of the fp32 run's, and its losses agree."""
    a32, m32 = _trained("fp32", 300)
    a16, m16 = _trained("bf16", 300)
    assert a16.precision.precision == "bf16" and a32.precision.precision == "fp32"
    w32, w16 = _flat(a32), _flat(a16)
    drift = float((w16 - w32).norm() / w32.norm())
    moved = float((w32 - _flat(Agent(dataclasses.replace(CFG, seed=0)))).norm() / w32.norm())
    # Measured: a drift of 0.3-0.5 % of the weights' norm over 300 updates, while training
    # moved them by 13-16 %; the losses agreed to 4 digits.
    assert 0 < drift < 0.02, drift
    assert drift < 0.1 * moved, (drift, moved)
    for key in ("critic_loss", "risk_loss", "recovery_risk", "alpha"):
        assert m16[key] == pytest.approx(m32[key], rel=0.02), key


def test_a_bf16_group_seed_equals_that_seed_alone() -> None:
    cfgs = [dataclasses.replace(CFG, precision="bf16", seed=s) for s in (0, 5, 9)]
    group = MultiSeedAgent(cfgs)
    reps = [_replays(c, c.seed) for c in cfgs]
    rngs = [np.random.default_rng(100 + i) for i in range(3)]
    group.train_on([r[0] for r in reps], [r[1] for r in reps], 20, rngs=rngs)
    alone = Agent(cfgs[1])
    alone.train_on(reps[1][0], reps[1][1], 20, rng=np.random.default_rng(101))
    assert torch.equal(_flat(group.agent(1)), _flat(alone))


@pytest.mark.parametrize(("trained_in", "resumed_in"), [("bf16", "fp32"), ("fp32", "bf16")])
def test_state_trained_in_one_precision_resumes_in_the_other(
    trained_in: str, resumed_in: str
) -> None:
    agent, _ = _trained(trained_in, 30)
    state = agent.state_dict()
    assert not [k for k, v in state.items() if v.dtype == torch.bfloat16]  # checkpoints: fp32
    other = Agent(dataclasses.replace(CFG, precision=resumed_in, seed=0))
    other.load_state_dict(state)
    assert torch.equal(_flat(other), _flat(agent))
    task, risk = _replays(CFG, 1)
    metrics = other.train_on(task, risk, 10, rng=np.random.default_rng(1))
    assert np.isfinite(list(metrics.values())).all()
    assert other.precision.precision == resumed_in


def test_precision_is_checked() -> None:
    with pytest.raises(ValueError, match=r"precision='fp16'.*\['fp32', 'bf16', 'auto'\]"):
        AgentConfig(precision="fp16")
    with pytest.raises(ValueError, match="precision='auto'"):
        prec.low_dtype("auto")  # only a resolved precision has a dtype


def test_explicit_precision_is_taken_as_asked() -> None:
    for p in ("fp32", "bf16"):
        choice = prec.resolve_precision(p, "cpu")
        assert (choice.requested, choice.precision, choice.probe_speedup) == (p, p, None)


def test_auto_without_bf16_units_is_fp32(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(prec, "bf16_hardware", lambda device: "none")
    choice = prec.resolve_precision("auto", "cpu")
    assert choice.precision == "fp32" and choice.probe_speedup is None


def test_auto_follows_the_probe(monkeypatch: pytest.MonkeyPatch) -> None:
    """With bf16 units, auto takes bf16 only when the probe beats fp32 by the margin."""
    monkeypatch.setattr(prec, "bf16_hardware", lambda device: "avx512_bf16")
    for speedup, expected in ((1.0, "fp32"), (prec.AUTO_MIN_SPEEDUP - 0.01, "fp32"), (2.0, "bf16")):
        monkeypatch.setattr(prec, "probe_speedup", lambda *a, s=speedup, **k: s)
        assert prec.resolve_precision("auto", "cpu").precision == expected


def test_the_probe_measures_both_precisions() -> None:
    speedup = prec.probe_speedup("cpu", 64, 64, rounds=2)
    assert np.isfinite(speedup) and speedup > 0

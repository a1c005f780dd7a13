"""MultiSeedAgent: a seed in a group is the lone Agent, in every format and every update."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bench.learner import synthetic_replays
from learner import Agent, AgentConfig, MultiSeedAgent, load_checkpoint, save_checkpoint

SMALL = AgentConfig(hidden=32, batch_size=16)
SEEDS = (0, 7, 3)
TOL = {"rtol": 1e-5, "atol": 1e-6}


def _configs(cfg: AgentConfig = SMALL) -> list[AgentConfig]:
    return [dataclasses.replace(cfg, seed=s) for s in SEEDS]


def _replays(cfg: AgentConfig = SMALL) -> list[tuple]:
    return [synthetic_replays(cfg, np.random.default_rng(50 + i)) for i in range(len(SEEDS))]


def _assert_states_close(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, v in want.items():
        if k.startswith(("rng.", "counters.")) or not v.is_floating_point():
            assert torch.equal(got[k], v), k
        else:
            torch.testing.assert_close(got[k], v, **TOL, msg=k)


def test_seed_in_a_group_updates_as_the_lone_agent() -> None:
    group = MultiSeedAgent(_configs())
    lone = [Agent(c) for c in _configs()]
    # Same initialisation as the lone agents, in exactly their format.
    for i, a in enumerate(lone):
        _assert_states_close(group.state_dict(i), a.state_dict())
    replays = _replays()
    rngs = [np.random.default_rng(i) for i in range(len(SEEDS))]
    for _ in range(3):
        batches = [
            (t.sample(16, g), r.sample(16, g)) for (t, r), g in zip(replays, rngs, strict=True)
        ]
        got = group.update([b[0] for b in batches], [b[1] for b in batches])
        for i, a in enumerate(lone):
            want = a.update(*batches[i])
            assert got[i] == pytest.approx(want, rel=1e-5, abs=1e-6)
    for i, a in enumerate(lone):
        _assert_states_close(group.state_dict(i), a.state_dict())
        w, lw = group.get_weights(i), a.get_weights()
        assert w.keys() == lw.keys()
        for k in w:
            np.testing.assert_allclose(w[k], lw[k], rtol=1e-5, atol=1e-6)
    # The seeds really differ from each other.
    s0, s1 = group.state_dict(0), group.state_dict(1)
    assert not torch.equal(s0["qf1.net.2.weight"], s1["qf1.net.2.weight"])
    assert group.counters()[2] == {"updates": 3, "risk_updates": 0, "version": 3}


def test_group_train_on_and_risk_only_match_lone_agents() -> None:
    group = MultiSeedAgent(_configs())
    lone = [Agent(c) for c in _configs()]
    replays = _replays()
    risks = [r for _, r in replays]
    got = group.train_on(
        [t for t, _ in replays], risks, 3, 16, [np.random.default_rng(i) for i in range(3)]
    )
    pre = group.train_on(None, risks, 2, 16, [np.random.default_rng(9) for _ in range(3)])
    for i, a in enumerate(lone):
        want = a.train_on(*replays[i], 3, 16, np.random.default_rng(i))
        assert got[i] == pytest.approx(want, rel=1e-5, abs=1e-6)
        want_pre = a.train_on(None, risks[i], 2, 16, np.random.default_rng(9))
        assert pre[i] == pytest.approx(want_pre, rel=1e-5, abs=1e-6)
        _assert_states_close(group.state_dict(i), a.state_dict())
    assert group.counters()[0] == {"updates": 3, "risk_updates": 2, "version": 5}


def test_plain_sac_group_matches_lone_agents() -> None:
    cfg = dataclasses.replace(SMALL, autotune_alpha=False)
    group = MultiSeedAgent(_configs(cfg))
    lone = [Agent(c) for c in _configs(cfg)]
    replays = _replays(cfg)
    tasks = [t for t, _ in replays]
    group.train_on(tasks, None, 2, 16, [np.random.default_rng(1) for _ in range(3)])
    for i, a in enumerate(lone):
        a.train_on(tasks[i], None, 2, 16, np.random.default_rng(1))
        _assert_states_close(group.state_dict(i), a.state_dict())


def test_seed_checkpoint_resumes_alone_and_in_a_group(tmp_path) -> None:
    replays = _replays()
    group = MultiSeedAgent(_configs())
    group.train_on(
        [t for t, _ in replays],
        [r for _, r in replays],
        3,
        16,
        [np.random.default_rng(i) for i in range(3)],
    )
    save_checkpoint(tmp_path / "seed1", group.agent(1))
    alone, meta = load_checkpoint(tmp_path / "seed1")
    assert meta["counters"]["updates"] == 3 and alone.config.seed == SEEDS[1]
    _assert_states_close(alone.state_dict(), group.state_dict(1))

    # Into seed 0 of a fresh group: it continues exactly as the lone resumed agent.
    other = MultiSeedAgent(_configs())
    other.load_state_dict(0, alone.state_dict())
    t, r = replays[1]
    task_b, risk_b = t.sample(16, np.random.default_rng(5)), r.sample(16, np.random.default_rng(6))
    fresh = [replays[j] for j in (1, 2)]
    task_list = [task_b] + [ft.sample(16, np.random.default_rng(0)) for ft, _ in fresh]
    risk_list = [risk_b] + [fr.sample(16, np.random.default_rng(0)) for _, fr in fresh]
    got = other.update(task_list, risk_list)[0]
    want = alone.update(task_b, risk_b)
    assert got == pytest.approx(want, rel=1e-5, abs=1e-6)
    _assert_states_close(other.state_dict(0), alone.state_dict())
    # The other seeds of that group were not touched by the load.
    assert other.counters()[1]["updates"] == 1


def test_group_refuses_mismatched_configs_and_views() -> None:
    with pytest.raises(ValueError, match="hidden"):
        MultiSeedAgent([SMALL, dataclasses.replace(SMALL, hidden=16, seed=1)])
    with pytest.raises(ValueError, match="at least one"):
        MultiSeedAgent([])
    group = MultiSeedAgent(_configs())
    scaled = dataclasses.replace(SMALL, obs_scale=(2.0,) * SMALL.obs_dim)
    with pytest.raises(ValueError, match="observation views"):
        group.load_state_dict(1, Agent(scaled).state_dict())
    with pytest.raises(ValueError, match="shape"):
        group.load_state_dict(1, Agent(dataclasses.replace(SMALL, hidden=16)).state_dict())
    with pytest.raises(RuntimeError, match="MultiSeedAgent"):
        group.agent(0).update(*[r.sample(4, np.random.default_rng(0)) for r in _replays()[0]])


def test_group_seed_acts_like_the_lone_agent() -> None:
    group = MultiSeedAgent(_configs())
    lone = Agent(_configs()[2])
    obs = np.random.default_rng(0).normal(size=(8, SMALL.obs_dim)).astype(np.float32)
    a, info = group.agent(2).act_batch(obs)
    b, lone_info = lone.act_batch(obs)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(info["recovery"], lone_info["recovery"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_group_runs_on_cuda_and_saves_a_normal_checkpoint(tmp_path) -> None:
    gpu = MultiSeedAgent([dataclasses.replace(c, device="cuda") for c in _configs()])
    replays = _replays()
    tasks, risks = [t for t, _ in replays], [r for _, r in replays]
    m = gpu.train_on(tasks, risks, 3, 16, [np.random.default_rng(i) for i in range(3)])
    assert all(np.isfinite(v) for d in m for v in d.values())
    assert gpu.state_dict(0)["qf1.net.0.weight"].device.type == "cuda"
    save_checkpoint(tmp_path / "ck", gpu.agent(2))
    with pytest.warns(UserWarning, match="reseeded"):
        alone, _ = load_checkpoint(tmp_path / "ck", device="cpu")
    w = gpu.get_weights(2)
    for k, v in alone.get_weights().items():
        np.testing.assert_array_equal(v, w[k])


def test_adam_without_the_fused_kernel_computes_the_same_update() -> None:
    fused, plain = MultiSeedAgent(_configs()), MultiSeedAgent(_configs())
    for opt in plain._stack.optimizers.values():
        opt.fused = False
    # Seeds at different steps, so both the per-seed and the shared-step paths run.
    lone = Agent(_configs()[1])
    lone.update(*(x.sample(16, np.random.default_rng(0)) for x in _replays()[1]))
    for g in (fused, plain):
        g.load_state_dict(1, lone.state_dict())
        assert not g._stack.optimizers["critic"].uniform
    replays = _replays()
    tasks, risks = [t for t, _ in replays], [r for _, r in replays]
    for g in (fused, plain):
        g.train_on(tasks, risks, 3, 16, [np.random.default_rng(i) for i in range(3)])
    for i in range(len(SEEDS)):
        _assert_states_close(plain.state_dict(i), fused.state_dict(i))
    assert float(fused.state_dict(1)["optim.critic.qf1.net.0.weight.step"]) == 4.0
    assert float(fused.state_dict(0)["optim.critic.qf1.net.0.weight.step"]) == 3.0

"""Learning checks with real torch: SAC solves a point-mass task; the safety critic and the
recovery policy learn a predictable violation rule."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from learner import Agent, AgentConfig, RiskReplay, TaskReplay


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    # These networks are small: a second intra-op thread barely helps, and on a shared
    # 2-core machine a spinning OpenMP thread made the same test 3-4x slower.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# -- SAC on a 2-D point mass -----------------------------------------------------------------
# State: position p in [-1, 1]^2; action: normalised velocity, p' = clip(p + 0.1 a).
# Reward -|p'|; the episode terminates at the goal (|p'| < 0.05), else truncates after 25 steps.
HORIZON = 25
SAC_STEPS = 2000  # environment steps, one update each after the random warm-up
WARMUP = 250
RETURN_THRESHOLD = -6.0  # optimal is about -2.5; a random policy scores about -18


def _reset(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1, 1, 2).astype(np.float32)


def _step(p: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, float, bool]:
    p2 = np.clip(p + 0.1 * np.clip(a, -1, 1), -1, 1).astype(np.float32)
    dist = float(np.linalg.norm(p2))
    return p2, -dist, dist < 0.05


def _mean_return(policy, episodes: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    returns = []
    for _ in range(episodes):
        p, total = _reset(rng), 0.0
        for _ in range(HORIZON):
            p, r, terminated = _step(p, policy(p, rng))
            total += r
            if terminated:
                break
        returns.append(total)
    return float(np.mean(returns))


@pytest.mark.slow
def test_sac_learns_point_mass_to_goal() -> None:
    cfg = AgentConfig(
        obs_dim=2,
        act_dim=2,
        task_obs_idx=(0, 1),
        risk_obs_idx=(0, 1),
        hidden=64,
        batch_size=128,
        use_recovery=False,
        seed=0,
    )
    agent, replay = Agent(cfg), TaskReplay(2, 2, capacity=SAC_STEPS)
    rng = np.random.default_rng(0)

    def random_policy(p: np.ndarray, r: np.random.Generator) -> np.ndarray:
        return r.uniform(-1, 1, 2)

    def greedy(p: np.ndarray, r: np.random.Generator) -> np.ndarray:
        return agent.act(p, deterministic=True)[0]

    random_return = _mean_return(random_policy, 50, seed=123)
    assert random_return < RETURN_THRESHOLD - 5  # the threshold is not reachable by chance
    assert _mean_return(greedy, 20, seed=999) < RETURN_THRESHOLD  # nor by the initial policy

    p, t = _reset(rng), 0
    for i in range(SAC_STEPS):
        a = rng.uniform(-1, 1, 2).astype(np.float32) if i < WARMUP else agent.act(p)[0]
        p2, r, terminated = _step(p, a)
        t += 1
        replay.add(p, a, r, p2, terminated)  # done = terminated only, never the time limit
        p = p2
        if terminated or t >= HORIZON:
            p, t = _reset(rng), 0
        if i >= WARMUP:
            agent.update(replay.sample(cfg.batch_size, rng), None)

    learned = _mean_return(greedy, 20, seed=999)
    assert learned > RETURN_THRESHOLD, f"return {learned:.2f} after {agent.updates} updates"


# -- safety critic and recovery on a synthetic violation rule ----------------------------------
# cost = 1 when |fx + 30 a_0| > 35 (N): predictable from the wrench and the action only.
SCALE = (40, 40, 40, 4, 4, 4, 0.15, 0.15, 0.15)
OFFSET = (0, 0, 0, 0, 0, 0, 0.5, 0, 0.25)
PRETRAIN_UPDATES = 1000


def _violation_data(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    obs = np.empty((n, 9), np.float32)
    obs[:, :3] = rng.uniform(-40, 40, (n, 3))
    obs[:, 3:6] = rng.uniform(-4, 4, (n, 3))
    obs[:, 6:] = rng.uniform(-0.1, 0.1, (n, 3)) + np.array(OFFSET[6:])
    action = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    push = obs[:, 0] + 30 * action[:, 0]
    cost = (np.abs(push) > 35).astype(np.float32)
    next_obs = obs.copy()
    next_obs[:, 0] = np.clip(push, -40, 40)
    return {"obs": obs, "action": action, "cost": cost, "next_obs": next_obs, "done": cost}


def _roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Mann-Whitney U statistic with average ranks for ties."""
    labels = labels.astype(bool)
    order = np.argsort(scores, kind="mergesort")
    _, inverse, counts = np.unique(scores[order], return_inverse=True, return_counts=True)
    avg_rank = np.bincount(inverse, weights=np.arange(1, len(scores) + 1)) / counts
    ranks = np.empty(len(scores))
    ranks[order] = avg_rank[inverse]
    n_pos, n_neg = labels.sum(), (~labels).sum()
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def test_roc_auc_helper() -> None:
    assert _roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert _roc_auc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5


@pytest.mark.slow
def test_safety_critic_separates_risky_pairs_and_recovery_lowers_risk() -> None:
    cfg = AgentConfig(hidden=64, obs_scale=SCALE, obs_offset=OFFSET, seed=0)  # tau_safe 2e-4
    agent = Agent(cfg)
    rng = np.random.default_rng(0)
    replay = RiskReplay(9, 4, capacity=20_000, violation_fraction=cfg.violation_fraction)
    replay.add_batch(_violation_data(20_000, rng))
    held_out = _violation_data(4000, np.random.default_rng(77))
    labels = held_out["cost"]

    auc_before = _roc_auc(agent.risk(held_out["obs"], held_out["action"]), labels)
    agent.pretrain(replay, PRETRAIN_UPDATES, batch_size=256, rng=rng)
    auc_after = _roc_auc(agent.risk(held_out["obs"], held_out["action"]), labels)
    assert auc_before < 0.75  # the untrained critic cannot tell
    assert auc_after > 0.9, f"ROC AUC {auc_after:.3f}"

    # Risky states: |fx| > 30 N, where a push in the wrong direction violates.
    obs = held_out["obs"][np.abs(held_out["obs"][:, 0]) > 30]
    task_action = agent.act_batch(obs)[1]["task_action"]
    rec_action = agent.recovery_action(obs)
    risk_task = agent.risk(obs, task_action).mean()
    risk_rec = agent.risk(obs, rec_action).mean()
    assert risk_rec < risk_task - 0.2, (risk_task, risk_rec)

    # And by the true rule: recovery pushes fx back towards zero.
    def violates(a: np.ndarray) -> float:
        return float(np.mean(np.abs(obs[:, 0] + 30 * a[:, 0]) > 35))

    assert violates(rec_action) < 0.05 < 0.3 < violates(task_action)

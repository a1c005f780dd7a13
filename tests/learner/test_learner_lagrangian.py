"""SAC-Lagrangian (learner.lagrangian): the PID multiplier rule, the update, checkpoints and
the learner process, with real torch and a real maze rollout actor."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from learner import (
    Agent,
    AgentConfig,
    CostReplay,
    LagrangianAgent,
    load_checkpoint,
    make_agent,
    make_replays,
    save_checkpoint,
)
from learner.actor import LearnerActor

CFG = AgentConfig(
    algorithm="sac-lag", constraints=("force", "tank"), hidden=64, batch_size=64,
    cost_limit=0.1, lagrange_kp=0.5, lagrange_ki=0.2, lagrange_kd=0.3, lagrange_window=2,
)  # fmt: skip


def test_the_config_names_the_learner_and_checks_the_sac_lag_fields():
    assert CFG.use_recovery is False  # sac-lag has no recovery policy
    assert AgentConfig.from_dict(CFG.to_dict()) == CFG
    assert isinstance(make_agent(CFG), LagrangianAgent)
    assert isinstance(make_agent(AgentConfig(hidden=16)), Agent)
    with pytest.raises(ValueError, match="make_agent"):
        Agent(CFG)
    for bad, message in [
        ({"algorithm": "ppo"}, "algorithm"),
        ({"algorithm": "sac-lag"}, "constraints"),  # none
        ({"algorithm": "sac-lag", "constraints": ("force", "force")}, "distinct"),
        ({"constraints": ("force",)}, "for recovery-rl"),
        ({"algorithm": "sac-lag", "constraints": ("force",), "cost_limit": -1.0}, ">= 0"),
        ({"algorithm": "sac-lag", "constraints": ("force",), "lagrange_window": 0}, ">= 1"),
    ]:
        with pytest.raises(ValueError, match=message):
            AgentConfig(**bad)


def test_pid_multiplier_rises_above_the_cost_limit_and_falls_to_zero_below():
    agent = LagrangianAgent(CFG)
    cfg = CFG
    # Force: every episode violates (J_c = 1 > 0.1); tank: never (J_c = 0 < 0.1).
    above = np.array([[1.0, 0.0], [1.0, 0.0]])
    lam, integral, prev = [], 0.0, None
    for _ in range(5):
        version = agent.version
        assert agent.observe_episode_costs(above) == 1  # one window of 2 episodes
        assert agent.version == version + 1  # the acting weights (multipliers) changed
        lam.append(agent.multipliers.copy())
        # The rule by hand: e = J - limit, I = max(0, I + e), D on rises only (none at first).
        e = 1.0 - cfg.cost_limit
        integral = max(0.0, integral + e)
        rise = 0.0 if prev is None else max(0.0, 1.0 - prev)
        prev = 1.0
        want = max(0.0, cfg.lagrange_kp * e + cfg.lagrange_ki * integral + cfg.lagrange_kd * rise)
        assert lam[-1][0] == pytest.approx(want)
        assert lam[-1][1] == 0.0  # below its limit: the integral stays clamped at 0
    assert all(b[0] > a[0] for a, b in itertools.pairwise(lam))  # rises every step
    # A partial window does not step: one episode of two.
    assert agent.observe_episode_costs(np.array([[0.0, 0.0]])) == 0
    assert agent.multipliers[0] == lam[-1][0]
    # Below the limit the multiplier falls, and reaches exactly 0 (no wind-up is left).
    below = np.zeros((2, 2))
    falling = [agent.multipliers[0]]
    assert agent.observe_episode_costs(below[:1]) == 1  # completes the window
    for _ in range(60):
        assert agent.observe_episode_costs(below) == 1
        falling.append(agent.multipliers[0])
    assert all(b <= a for a, b in itertools.pairwise(falling))
    assert falling[-1] == 0.0 and agent.multipliers[1] == 0.0
    assert falling[-10:] == [0.0] * 10  # and it stays there
    info = agent.lagrange_info()
    assert info == {"lagrange_force": 0.0, "lagrange_tank": 0.0}
    # The derivative term acts on rises of the episode cost only.
    agent.observe_episode_costs(np.array([[0.5, 0.0], [0.5, 0.0]]))
    with_d = agent.multipliers[0]
    e = 0.5 - cfg.cost_limit
    assert with_d == pytest.approx(
        cfg.lagrange_kp * e + cfg.lagrange_ki * e + cfg.lagrange_kd * 0.5
    )
    with pytest.raises(ValueError, match="expected finite"):
        agent.observe_episode_costs(np.ones((2, 3)))


def _bandit(n: int = 512, seed: int = 0) -> tuple[dict, dict]:
    """One-step episodes: force cost 1 where the first action entry is > 0, else 0; the tank
    cost never fires; no reward. Q_c is then the immediate cost."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 9)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    cost = np.zeros((n, 2), np.float32)
    cost[:, 0] = act[:, 0] > 0
    done = np.ones(n, np.float32)
    task = {"obs": obs, "action": act, "reward": np.zeros(n, np.float32), "next_obs": obs,
            "done": done}  # fmt: skip
    risk = {"obs": obs, "action": act, "cost": cost, "next_obs": obs, "done": done}
    return task, risk


def _policy_cost(agent: LagrangianAgent, obs: np.ndarray) -> tuple[float, float]:
    """Mean estimated force cost Q_c(s, pi(s)) of the policy's mode, and the true cost."""
    a, _ = agent.act_batch(obs, deterministic=True)
    return float(agent.cost_values(obs, a)[:, 0].mean()), float((a[:, 0] > 0).mean())


@pytest.mark.slow
def test_an_update_trains_the_cost_critics_and_the_multiplier_lowers_the_cost():
    torch.set_num_threads(1)
    cfg = AgentConfig(
        algorithm="sac-lag", constraints=("force", "tank"), hidden=64, batch_size=128, lr=1e-3
    )
    agent = LagrangianAgent(cfg)
    task, risk = _bandit()
    replays = make_replays(cfg)
    assert isinstance(replays[1], CostReplay)
    replays[0].add_batch(task)
    replays[1].add_batch(risk)
    before = {k: v.clone() for k, v in agent.cost_critics.state_dict().items()}
    actor_before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    m = agent.update(task, risk)
    assert set(m) >= {"critic_loss", "cost_critic_loss", "actor_loss", "cost_q_force", "alpha"}
    assert m["lagrange_force"] == 0.0
    changed = [
        k for k, v in agent.cost_critics.state_dict().items() if not torch.equal(v, before[k])
    ]
    assert any(k.startswith("force.net") for k in changed)
    assert any(k.startswith("tank.net") for k in changed)
    assert not any(".view." in k for k in changed)
    assert any(not torch.equal(v, actor_before[k]) for k, v in agent.actor.state_dict().items())

    # The cost critics learn the costs (the multipliers still 0: the actor ignores them).
    rng = np.random.default_rng(1)
    first = agent.train_on(*replays, 1, rng=rng)["cost_critic_loss"]
    fitted = agent.train_on(*replays, 300, rng=rng)
    assert fitted["cost_critic_loss"] < 0.5 * first
    qc = agent.cost_values(risk["obs"], risk["action"])
    costly = risk["cost"][:, 0] > 0
    assert qc[costly, 0].mean() > 0.7 and qc[~costly, 0].mean() < 0.3
    assert abs(qc[:, 1]).mean() < 0.1  # the tank cost never fired

    # A large multiplier makes the actor lower its estimated (and its true) cost.
    est0, true0 = _policy_cost(agent, task["obs"])
    agent.pid_step(np.array([20.0, 0.0]))  # J_c far above the limit
    assert agent.multipliers[0] > 10
    last = agent.train_on(*replays, 300, rng=rng)
    est1, true1 = _policy_cost(agent, task["obs"])
    assert est1 < est0 - 0.1 and est1 < 0.3, (est0, est1)
    assert true1 < true0, (true0, true1)
    assert last["lagrange_force"] == agent.multipliers[0]


def _trained(cfg: AgentConfig = CFG) -> tuple[LagrangianAgent, tuple]:
    agent = LagrangianAgent(cfg)
    task, risk = _bandit(64)
    replays = make_replays(cfg)
    replays[0].add_batch(task)
    replays[1].add_batch(risk)
    agent.train_on(*replays, 3, batch_size=16, rng=np.random.default_rng(0))
    agent.observe_episode_costs(np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]]))  # a partial window
    agent.act_batch(task["obs"])  # advances the acting RNG, which must be restored too
    return agent, replays


def test_checkpoint_round_trip_is_exact_and_resumes_exactly(tmp_path):
    agent, replays = _trained()
    path = save_checkpoint(tmp_path / "ckpt", agent, extra_meta={"run": "x"})
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "weights.safetensors"]
    loaded, meta = load_checkpoint(path, expected_config=CFG)
    assert isinstance(loaded, LagrangianAgent) and loaded.config == CFG
    assert meta["config"]["algorithm"] == "sac-lag" and meta["extra"] == {"run": "x"}
    sa, sb = agent.state_dict(), loaded.state_dict()
    assert sa.keys() == sb.keys()
    assert {"lagrange.multiplier", "lagrange.integral", "lagrange.window_count"} <= set(sa)
    assert any(k.startswith("optim.cost_critic.cost_critics.force.") for k in sa)
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and torch.equal(sa[k], sb[k]), k
    # Both go on identically: updates, the PID window in progress, acting.
    costs = np.array([[1.0, 0.0], [0.0, 0.0]])
    for a in (agent, loaded):
        a.train_on(*replays, 2, batch_size=16, rng=np.random.default_rng(7))
        a.observe_episode_costs(costs)
    obs = np.random.default_rng(1).normal(size=(8, 9)).astype(np.float32)
    for deterministic in (False, True):
        x, ix = agent.act_batch(obs, deterministic)
        y, iy = loaded.act_batch(obs, deterministic)
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(ix["risk"], iy["risk"])
        assert not ix["recovery"].any()
    sa, sb = agent.state_dict(), loaded.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    # Another learner's checkpoint does not fit this config.
    save_checkpoint(tmp_path / "rrl", Agent(AgentConfig(hidden=64)))
    with pytest.raises(ValueError, match="algorithm"):
        load_checkpoint(tmp_path / "rrl", expected_config=CFG)


def test_weights_carry_the_policy_the_cost_critics_and_the_multipliers():
    agent, _ = _trained()
    weights = agent.get_weights()
    assert {k.split(".")[0] for k in weights} == {"actor", "cost_critics", "lagrange"}
    copy = LagrangianAgent(CFG)
    copy.set_weights(weights, version=9)
    assert copy.version == 9
    np.testing.assert_array_equal(copy.multipliers, agent.multipliers)
    obs = np.zeros((3, 9), np.float32)
    a, ia = agent.act_batch(obs, deterministic=True)
    b, ib = copy.act_batch(obs, deterministic=True)
    np.testing.assert_array_equal(a, b)
    # The risk is the multiplier-weighted cost estimate of the executed action.
    lam = agent.multipliers
    want = agent.cost_values(obs, a) @ lam / (1 + lam.sum())
    np.testing.assert_allclose(ia["risk"], want, rtol=1e-5)
    np.testing.assert_array_equal(ib["risk"], ia["risk"])
    with pytest.raises(ValueError, match="missing"):
        copy.set_weights({k: v for k, v in weights.items() if k != "lagrange.multiplier"})


def test_the_learner_process_takes_rollout_fragments_with_per_constraint_costs():
    from actors.agents import maze_agent_config
    from actors.rollout import RolloutActor
    from maze.config import VIOLATION_TYPES

    torch.set_num_threads(1)
    cfg = maze_agent_config(
        algorithm="sac-lag", constraints=VIOLATION_TYPES, hidden=32, batch_size=16,
        lagrange_window=1, task_replay_capacity=1000, risk_replay_capacity=1000,
    )  # fmt: skip
    actor = RolloutActor(cfg.to_dict(), config="eb8-ef7", max_steps=20, random_steps=10)
    learner = LearnerActor([cfg], num_threads=1)
    frag = actor.collect(80)
    costs = frag["risk"]["cost"]
    assert costs.shape == (80, 3) and set(np.unique(costs)) <= {0.0, 1.0}
    # Every constraint is enforced in eb8-ef7: a step costs where it terminated on a violation.
    eps = frag["episodes"]
    assert (costs.any(1) <= frag["task"]["done"].astype(bool)).all()
    assert costs.any(1).sum() == eps["violation"].sum()
    # One row per episode that did not begin in the 10 random warm-up steps.
    first = np.cumsum(eps["steps"]) - eps["steps"]
    kept = first >= 10
    assert frag["episode_costs"].shape == (int(kept.sum()), 3)
    for j, name in enumerate(VIOLATION_TYPES):
        np.testing.assert_array_equal(frag["episode_costs"][:, j], eps[f"violation_{name}"][kept])
    assert not frag["recovery"].any()
    np.testing.assert_array_equal(frag["task"]["action"], frag["risk"]["action"])

    learner.add_fragment(0, frag)
    agent = learner.agent.agent(0)
    assert agent._pid_counts["steps"] == int(kept.sum())  # window of 1 episode
    [out] = learner.train(4)
    assert out["updates"] == 4 and set(agent.lagrange_info()) <= set(out)
    assert {"lagrange_force", "lagrange_tank", "lagrange_flow"} <= set(learner.counters(0))
    version, weights = learner.get_weights(0)
    assert actor.set_weights(weights, version) == version
    state = learner.state(0)
    fresh = LearnerActor([cfg.to_dict()], num_threads=1)
    fresh.load_state(0, state["agent"], state["task_replay"], state["risk_replay"], 80)
    kept_keys = ("updates", "version", "env_steps", "risk_replay_size", "lagrange_force")
    assert {k: fresh.counters(0)[k] for k in kept_keys} == {
        k: learner.counters(0)[k] for k in kept_keys
    }
    offline = {**frag["risk"], "cost": costs.max(1)}  # a Recovery RL risk dataset
    with pytest.raises(ValueError, match="pre-train"):
        learner.pretrain(offline, 1)
    with pytest.raises(ValueError, match="episode costs"):
        learner.add_fragment(0, {k: v for k, v in frag.items() if k != "episode_costs"})


def test_a_safetensors_header_length_with_low_byte_0x80_is_not_taken_for_a_pickle(tmp_path):
    """A sac-lag agent of eb8-ef7 (three cost critics) has such a header: 22144 = 0x5680."""
    import hashlib

    from safetensors.torch import save

    import learner.checkpoint as ckpt

    name = next("x" * n for n in range(1, 300) if save({"x" * n: torch.zeros(1)})[:1] == b"\x80")
    blob = save({name: torch.zeros(1)})
    path = tmp_path / "weights.safetensors"
    path.write_bytes(blob)
    out = ckpt._read_weights(path, {"weights_sha256": hashlib.sha256(blob).hexdigest()})
    assert list(out) == [name]

"""Agent: recovery switching, seeding, weights for actors, exact resume, update targets."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from learner import ACTING_MODULES, Agent, AgentConfig, TanhGaussianPolicy
from learner.networks import LOG_STD_MAX, LOG_STD_MIN, ObsView

SMALL = AgentConfig(hidden=32, batch_size=16)


def _obs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, SMALL.obs_dim)).astype(np.float32)


def _batches(n: int, seed: int = 0) -> tuple[dict, dict]:
    rng = np.random.default_rng(seed)
    obs, next_obs = _obs(n, seed), _obs(n, seed + 1)
    action = rng.uniform(-1, 1, (n, SMALL.act_dim)).astype(np.float32)
    cost = (rng.random(n) < 0.3).astype(np.float32)
    task = {
        "obs": obs,
        "action": action,
        "reward": rng.normal(size=n).astype(np.float32),
        "next_obs": next_obs,
        "done": cost,
    }
    risk = {"obs": obs, "action": action, "cost": cost, "next_obs": next_obs, "done": cost}
    return task, risk


def _with_risk_bias(agent: Agent, bias: float) -> dict[str, np.ndarray]:
    """Weights whose safety-critic heads output sigmoid(bias) regardless of input."""
    w = agent.get_weights()
    for head in ("head1", "head2"):
        w[f"safety_critic.{head}.4.weight"][:] = 0.0
        w[f"safety_critic.{head}.4.bias"][:] = bias
    return w


# -- action selection ----------------------------------------------------------------


@pytest.mark.parametrize("deterministic", [True, False])
def test_recovery_replaces_the_task_action_exactly_when_risk_exceeds_eps(
    deterministic: bool,
) -> None:
    obs = _obs(256)
    risks = Agent(SMALL).act_batch(obs, deterministic=True)[1]["risk"]
    eps = float(np.median(risks))  # puts about half of the states on each side
    agent = Agent(dataclasses.replace(SMALL, eps_risk=eps))

    executed, info = agent.act_batch(obs, deterministic=deterministic)
    switch = info["recovery"]
    np.testing.assert_array_equal(switch, info["risk"] > eps)
    assert 0 < switch.sum() < len(obs), "both branches must occur"
    rec = agent.recovery_action(obs)
    np.testing.assert_array_equal(executed[switch], rec[switch])
    np.testing.assert_array_equal(executed[~switch], info["task_action"][~switch])
    # The reported risk is the safety critic's value of the PROPOSED action.
    np.testing.assert_allclose(info["risk"], agent.risk(obs, info["task_action"]), rtol=1e-6)
    if deterministic:
        np.testing.assert_array_equal(info["risk"], risks)
    assert np.all(np.abs(executed) <= 1.0)


def test_switch_follows_the_safety_critic_weights() -> None:
    agent = Agent(SMALL)
    obs = _obs(32)
    agent.set_weights(_with_risk_bias(agent, 5.0))  # risk 0.993 > 0.65 everywhere
    executed, info = agent.act_batch(obs)
    assert info["recovery"].all()
    np.testing.assert_array_equal(executed, agent.recovery_action(obs))
    agent.set_weights(_with_risk_bias(agent, -5.0))  # risk 0.007 everywhere
    executed, info = agent.act_batch(obs)
    assert not info["recovery"].any()
    np.testing.assert_array_equal(executed, info["task_action"])


def test_use_recovery_false_is_plain_sac() -> None:
    agent = Agent(dataclasses.replace(SMALL, use_recovery=False))
    agent.set_weights(_with_risk_bias(agent, 5.0))
    executed, info = agent.act_batch(_obs(16))
    assert not info["recovery"].any() and np.all(info["risk"] > 0.65)
    np.testing.assert_array_equal(executed, info["task_action"])


def test_single_act_matches_the_batched_path() -> None:
    obs = _obs(1)[0]
    a1, info1 = Agent(SMALL).act(obs)
    a2, info2 = Agent(SMALL).act_batch(obs[None])
    np.testing.assert_array_equal(a1, a2[0])
    assert a1.shape == (SMALL.act_dim,) and a1.dtype == np.float32
    assert isinstance(info1["recovery"], bool) and isinstance(info1["risk"], float)
    assert info1["risk"] == pytest.approx(float(info2["risk"][0]))
    det = Agent(SMALL).act(obs, deterministic=True)[0]
    assert not np.array_equal(det, a1)  # sampling noise is really there by default


def test_act_refuses_bad_observations() -> None:
    agent = Agent(SMALL)
    with pytest.raises(ValueError, match="shape"):
        agent.act(np.zeros(SMALL.obs_dim + 1))
    with pytest.raises(ValueError, match="NaN"):
        agent.act(np.full(SMALL.obs_dim, np.nan))


# -- seeding, weights, state -----------------------------------------------------------


def test_same_seed_same_agent_and_global_rng_untouched() -> None:
    before = torch.get_rng_state()
    a, b, c = Agent(SMALL), Agent(SMALL), Agent(dataclasses.replace(SMALL, seed=1))
    assert torch.equal(before, torch.get_rng_state())
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["actor.net.0.weight"], sc["actor.net.0.weight"])
    obs = _obs(8)
    for _ in range(3):
        np.testing.assert_array_equal(a.act_batch(obs)[0], b.act_batch(obs)[0])
    task, risk = _batches(16)
    ma, mb = a.update(task, risk), b.update(task, risk)
    assert ma == mb


def test_weights_are_numpy_copies_that_transfer_the_policy() -> None:
    learner = Agent(SMALL)
    task, risk = _batches(16)
    for _ in range(3):
        learner.update(task, risk)
    weights = learner.get_weights()
    assert {k.split(".")[0] for k in weights} == set(ACTING_MODULES)
    assert all(isinstance(v, np.ndarray) for v in weights.values())
    weights["actor.net.0.weight"][:] = 0.0  # must not reach into the learner
    assert learner.actor.net[0].weight.abs().sum() > 0

    actor = Agent(dataclasses.replace(SMALL, seed=5))
    actor.set_weights(learner.get_weights(), version=learner.version)
    assert actor.version == learner.version == 3
    obs = _obs(32)
    a, ia = actor.act_batch(obs, deterministic=True)
    b, ib = learner.act_batch(obs, deterministic=True)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ia["recovery"], ib["recovery"])


def test_set_weights_refuses_mismatches() -> None:
    agent = Agent(SMALL)
    w = agent.get_weights()
    with pytest.raises(ValueError, match=r"actor\.net\.0\.weight: shape"):
        agent.set_weights({**w, "actor.net.0.weight": np.zeros((3, 3), np.float32)})
    with pytest.raises(ValueError, match="missing"):
        agent.set_weights({k: v for k, v in w.items() if not k.startswith("recovery.")})


def test_state_dict_resume_is_exact() -> None:
    task, risk = _batches(16)
    a = Agent(SMALL)
    for _ in range(4):
        a.update(task, risk)
    a.update_risk(risk)
    a.act_batch(_obs(4))
    b = Agent(SMALL)
    b.load_state_dict(a.state_dict())
    assert (b.updates, b.risk_updates, b.version) == (4, 1, 5)
    # Continue both: same metrics, same acting noise, identical tensors afterwards.
    assert a.update(task, risk) == b.update(task, risk)
    np.testing.assert_array_equal(a.act_batch(_obs(4))[0], b.act_batch(_obs(4))[0])
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(k.startswith("optim.critic.") and k.endswith("exp_avg_sq") for k in sa)
    assert all(isinstance(v, torch.Tensor) for v in sa.values())


def test_load_state_dict_names_mis_shaped_tensors() -> None:
    state = Agent(dataclasses.replace(SMALL, hidden=16)).state_dict()
    with pytest.raises(ValueError, match=r"shape \(16, 9\), expected \(32, 9\)"):
        Agent(SMALL).load_state_dict(state)


# -- what an update computes ---------------------------------------------------------------


def test_safety_target_masks_violations_terminals_and_bootstraps_otherwise() -> None:
    cfg = dataclasses.replace(SMALL, gamma_safe=0.85)
    obs, next_obs = _obs(8), _obs(8, seed=2)
    act = np.zeros((8, cfg.act_dim), np.float32)

    def target_mean(cost: float, done: float) -> tuple[float, float]:
        agent = Agent(cfg)
        batch = {
            "obs": obs,
            "action": act,
            "cost": np.full(8, cost, np.float32),
            "next_obs": next_obs,
            "done": np.full(8, done, np.float32),
        }
        # Replay the update's noise to compute the bootstrap the update should use.
        gen = torch.Generator().set_state(agent._learn_gen.get_state())
        with torch.no_grad():
            a_next, _ = agent.actor.sample(torch.as_tensor(next_obs), gen)
            boot = agent.safety_critic_target.risk(torch.as_tensor(next_obs), a_next)
        got = agent.update_risk(batch)["risk_target_mean"]
        return got, float(boot.mean())

    assert target_mean(1.0, 1.0)[0] == pytest.approx(1.0)  # violation: exactly 1
    assert target_mean(0.0, 1.0)[0] == pytest.approx(0.0)  # goal: no future risk
    got, boot = target_mean(0.0, 0.0)  # ongoing or truncated: discounted bootstrap
    assert got == pytest.approx(0.85 * boot, rel=1e-5) and boot > 0.1


def test_fixed_alpha_stays_and_autotuned_alpha_moves() -> None:
    task, risk = _batches(16)
    fixed = Agent(dataclasses.replace(SMALL, autotune_alpha=False))
    tuned = Agent(SMALL)
    for _ in range(20):
        mf, mt = fixed.update(task, risk), tuned.update(task, risk)
    assert mf["alpha"] == pytest.approx(0.2) and "alpha_loss" not in mf
    assert mt["alpha"] != pytest.approx(0.2, abs=1e-4)
    expected = {"critic_loss", "actor_loss", "alpha", "risk_loss", "risk_mean", "recovery_risk"}
    assert expected <= mt.keys() and all(math.isfinite(v) for v in mt.values())


def test_tanh_gaussian_log_prob_and_bounds() -> None:
    torch.manual_seed(0)
    view = ObsView(range(3), [0.0] * 3, [1.0] * 3)
    pi = TanhGaussianPolicy(view, act_dim=2, hidden=16)
    obs = torch.randn(512, 3)
    action, logp = pi.sample(obs, torch.Generator().manual_seed(1))
    mean, log_std = pi(obs)
    assert torch.all(log_std >= LOG_STD_MIN) and torch.all(log_std <= LOG_STD_MAX)
    assert torch.all(action.abs() < 1)
    # Reference: density of u = atanh(a) under N(mean, std), times |d atanh / da|.
    u = torch.atanh(action.double())
    ref = torch.distributions.Normal(mean.double(), log_std.exp().double()).log_prob(u)
    ref = (ref - torch.log1p(-(action.double() ** 2))).sum(-1)
    torch.testing.assert_close(logp.double(), ref, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(pi.mode(obs), torch.tanh(mean))


# -- the stacked update against the two-separate-networks formulation ------------------------


class _SeparateNetworks:
    """The update written with one module per network (qf1 and qf2, head1 and head2 apart)
    and plain per-parameter Adam, from copies of an agent's initial state."""

    def __init__(self, agent: Agent) -> None:
        self.cfg = agent.config
        names = ("actor", "qf1", "qf2", "safety_critic", "recovery")
        self.nets = {n: copy.deepcopy(getattr(agent, n)) for n in names}
        self.nets["qf1_target"] = copy.deepcopy(agent.qf1_target)
        self.nets["qf2_target"] = copy.deepcopy(agent.qf2_target)
        self.nets["safety_critic_target"] = copy.deepcopy(agent.safety_critic_target)
        self.log_alpha = agent.log_alpha.detach().clone().requires_grad_(True)
        n = self.nets

        def adam(*modules: torch.nn.Module) -> torch.optim.Adam:
            params = [p for m in modules for p in m.parameters()]
            return torch.optim.Adam(params, lr=self.cfg.lr, foreach=False, fused=False)

        self.opt = {
            "critic": adam(n["qf1"], n["qf2"]),
            "actor": adam(n["actor"]),
            "alpha": torch.optim.Adam([self.log_alpha], lr=self.cfg.lr, foreach=False),
            "safety": adam(n["safety_critic"]),
            "recovery": adam(n["recovery"]),
        }
        self.gen = torch.Generator().set_state(agent._learn_gen.get_state())

    def _step(self, name: str, loss: torch.Tensor) -> None:
        self.opt[name].zero_grad()
        loss.backward()
        self.opt[name].step()

    def update(self, task: dict, risk: dict) -> dict[str, float]:
        cfg, n, gen = self.cfg, self.nets, self.gen
        t = {k: torch.as_tensor(v).float() for k, v in task.items()}
        r = {k: torch.as_tensor(v).float() for k, v in risk.items()}
        critics = [p for m in (n["qf1"], n["qf2"]) for p in m.parameters()]
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a2, logp2 = n["actor"].sample(t["next_obs"], gen)
            q2 = torch.minimum(
                n["qf1_target"](t["next_obs"], a2), n["qf2_target"](t["next_obs"], a2)
            )
            target = cfg.reward_scale * t["reward"] + cfg.gamma * (1 - t["done"]) * (
                q2 - alpha * logp2
            )
        q1 = n["qf1"](t["obs"], t["action"])
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(n["qf2"](t["obs"], t["action"]), target)
        self._step("critic", critic_loss)
        for p in critics:
            p.requires_grad_(False)
        a_pi, logp = n["actor"].sample(t["obs"], gen)
        q_pi = torch.minimum(n["qf1"](t["obs"], a_pi), n["qf2"](t["obs"], a_pi))
        actor_loss = (alpha * logp - q_pi).mean()
        self._step("actor", actor_loss)
        for p in critics:
            p.requires_grad_(True)
        alpha_loss = -(self.log_alpha * (logp.detach() + cfg.target_entropy)).mean()
        self._step("alpha", alpha_loss)
        with torch.no_grad():
            for tgt, src in (("qf1_target", "qf1"), ("qf2_target", "qf2")):
                for pt, ps in zip(n[tgt].parameters(), n[src].parameters(), strict=True):
                    pt.lerp_(ps, cfg.tau)

        sc = n["safety_critic"]
        with torch.no_grad():
            a2, _ = n["actor"].sample(r["next_obs"], gen)
            risk_next = n["safety_critic_target"].risk(r["next_obs"], a2)
            risk_target = r["cost"] + (1 - r["cost"]) * cfg.gamma_safe * (1 - r["done"]) * risk_next
        h1, h2 = sc(r["obs"], r["action"])
        risk_loss = F.mse_loss(h1, risk_target) + F.mse_loss(h2, risk_target)
        self._step("safety", risk_loss)
        for p in sc.parameters():
            p.requires_grad_(False)
        a_rec, _ = n["recovery"].sample(r["obs"], gen)
        recovery_loss = sc.risk(r["obs"], a_rec).mean()
        self._step("recovery", recovery_loss)
        for p in sc.parameters():
            p.requires_grad_(True)
        with torch.no_grad():
            pairs = zip(n["safety_critic_target"].parameters(), sc.parameters(), strict=True)
            for pt, ps in pairs:
                pt.lerp_(ps, cfg.tau_safe)
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "q_mean": q1.mean(),
            "alpha_loss": alpha_loss,
            "risk_loss": risk_loss,
            "risk_target_mean": risk_target.mean(),
            "recovery_risk": recovery_loss,
        }
        return {k: float(v.detach()) for k, v in metrics.items()}


def test_stacked_update_matches_separate_networks() -> None:
    agent = Agent(SMALL)
    ref = _SeparateNetworks(agent)
    for i in range(3):
        task, risk = _batches(16, seed=10 + i)
        got, want = agent.update(task, risk), ref.update(task, risk)
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    for name, module in ref.nets.items():
        for k, v in module.state_dict().items():
            torch.testing.assert_close(
                getattr(agent, name).state_dict()[k], v, rtol=1e-5, atol=1e-6, msg=f"{name}.{k}"
            )
    torch.testing.assert_close(agent.log_alpha.detach(), ref.log_alpha.detach())
    # Same noise stream consumed in the same amounts.
    assert torch.equal(agent._learn_gen.get_state(), ref.gen.get_state())
    # Adam moments agree too (the checkpoint's optim.* entries).
    state = agent.state_dict()
    qf2_w = ref.nets["qf2"].net[2].weight
    torch.testing.assert_close(
        state["optim.critic.qf2.net.2.weight.exp_avg_sq"],
        ref.opt["critic"].state[qf2_w]["exp_avg_sq"],
        rtol=1e-5,
        atol=1e-9,
    )


def test_update_many_and_train_on_equal_single_updates() -> None:
    from bench.learner import synthetic_replays

    cfg = SMALL
    task_rb, risk_rb = synthetic_replays(cfg, np.random.default_rng(3))
    a, b, c = Agent(cfg), Agent(cfg), Agent(cfg)
    rng_a, rng_b, rng_c = (np.random.default_rng(9) for _ in range(3))
    singles = [a.update(task_rb.sample(16, rng_a), risk_rb.sample(16, rng_a)) for _ in range(4)]
    many = b.update_many((task_rb.sample(16, rng_b), risk_rb.sample(16, rng_b)) for _ in range(4))
    chunk = c.train_on(task_rb, risk_rb, 4, 16, rng_c)
    for k in singles[0]:
        mean = float(np.mean([m[k] for m in singles]))
        assert many[k] == pytest.approx(mean, rel=1e-6, abs=1e-7)
        assert chunk[k] == pytest.approx(mean, rel=1e-6, abs=1e-7)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) and torch.equal(sa[k], sc[k]) for k in sa)
    assert c.updates == 4 and c.version == 4


def test_state_views_must_agree() -> None:
    agent = Agent(SMALL)
    state = agent.state_dict()
    state["qf2.view.scale"] = state["qf2.view.scale"] * 2
    with pytest.raises(ValueError, match=r"qf2\.view\.scale"):
        Agent(SMALL).load_state_dict(state)

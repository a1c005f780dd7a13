"""SAC-Lagrangian in the stacked engine (learner.stacked_lagrangian): its hand-written
gradients against torch autograd of the same losses, a seed in a group against that seed
alone, and the whole step against the sequential autograd update with torch's Adam."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from learner import AgentConfig, CostReplay, LagrangianAgent, TaskReplay, make_replays
from learner.gradients import (
    cost_critic_grads,
    critic_grads,
    feature_major,
    lagrangian_actor_grads,
)
from learner.lagrangian import LagrangianGroup
from learner.networks import squashed_sample

CFG = AgentConfig(
    algorithm="sac-lag", constraints=("force", "tank", "flow"), hidden=32, batch_size=16,
    lagrange_window=1,
)  # fmt: skip
SEEDS = (0, 7, 3)
TOL = {"rtol": 1e-5, "atol": 1e-6}


def _configs(cfg: AgentConfig = CFG) -> list[AgentConfig]:
    return [dataclasses.replace(cfg, seed=s) for s in SEEDS]


def _replays(cfg: AgentConfig, seed: int, n: int = 256) -> tuple[TaskReplay, CostReplay]:
    """A task replay and a cost replay of random transitions (some costs, some terminals)."""
    rng = np.random.default_rng(seed)
    k = len(cfg.constraints)
    obs = rng.normal(size=(n, cfg.obs_dim)).astype(np.float32)
    next_obs = rng.normal(size=(n, cfg.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, cfg.act_dim)).astype(np.float32)
    done = (rng.random(n) < 0.2).astype(np.float32)
    cost = (rng.random((n, k)) < 0.3).astype(np.float32)
    reward = rng.normal(size=n).astype(np.float32)
    task, risk = make_replays(cfg)
    task.add_batch(
        {"obs": obs, "action": act, "reward": reward, "next_obs": next_obs, "done": done}
    )
    risk.add_batch({"obs": obs, "action": act, "cost": cost, "next_obs": next_obs, "done": done})
    return task, risk


def _set_multipliers(agents: list[LagrangianAgent]) -> None:
    """Different, nonzero multipliers per seed (one PID step on a made-up episode cost)."""
    for i, a in enumerate(agents):
        a.pid_step(np.linspace(0.5, 2.0, len(a.constraints)) * (i + 1))
        assert (a.multipliers > 0).all()


# -- the gradients against autograd ----------------------------------------------------------


def _slice(stacked: torch.Tensor, member: int, shape: torch.Size, members: int) -> torch.Tensor:
    """Member `member` of a stacked tensor (2-D when it holds one member), as `shape`."""
    one = stacked if members == 1 else stacked[member]
    return one.reshape(shape)


def _check(
    grads: list[torch.Tensor], nets: list[torch.nn.Module], want: list[tuple[torch.Tensor, ...]]
) -> None:
    """grads: stacked gradients of the networks `nets` (seed-major members); want[m]: the
    autograd gradients of member m's parameters."""
    for m, (net, ref) in enumerate(zip(nets, want, strict=True)):
        for layer, (p, w) in enumerate(zip(net.parameters(), ref, strict=True)):
            got = _slice(grads[layer], m, p.shape, len(nets))
            torch.testing.assert_close(got, w, **TOL, msg=f"member {m} layer {layer}")


@pytest.mark.parametrize("seeds", [1, 3])
def test_the_stacked_gradients_match_autograd_of_the_same_losses(seeds: int) -> None:
    group = LagrangianGroup(_configs()[:seeds])
    agents, stack, cfg = group.agents, group._stack, CFG
    _set_multipliers(agents)
    s, b, k, a_dim = seeds, 24, len(cfg.constraints), cfg.act_dim
    gen = torch.Generator().manual_seed(seeds)
    obs = torch.randn(s, b, cfg.obs_dim, generator=gen)
    next_obs = torch.randn(s, b, cfg.obs_dim, generator=gen)
    act = torch.rand(s, b, a_dim, generator=gen) * 2 - 1
    rew = torch.randn(s, b, generator=gen)
    cost = (torch.rand(s, k, b, generator=gen) < 0.3).float()
    done = (torch.rand(s, b, generator=gen) < 0.2).float()
    noise = torch.randn(3, s, b, a_dim, generator=gen)
    log_alpha = torch.log(torch.rand(s, generator=gen) * 0.3 + 0.05)
    alpha = log_alpha.exp()
    lam = torch.stack([torch.as_tensor(a.multipliers, dtype=torch.float32) for a in agents])
    x, x_next = feature_major(stack.view(obs)), feature_major(stack.view(next_obs))
    nets = stack.nets
    with torch.no_grad():
        got_critic, *_ = critic_grads(
            nets["critic"].params, nets["critic_target"].params, nets["actor"].params,
            x, x_next, act.transpose(1, 2), rew, done, noise[0], alpha.unsqueeze(1),
            cfg.reward_scale, cfg.gamma,
        )  # fmt: skip
        got_cost, _ = cost_critic_grads(
            nets["cost"].params, nets["cost_target"].params, nets["actor"].params,
            x, x_next, act.transpose(1, 2), cost, done, noise[1], cfg.gamma_safe,
        )  # fmt: skip
        got_actor, *_ = lagrangian_actor_grads(
            nets["actor"].params, nets["critic"].params, nets["cost"].params,
            x, noise[2], alpha.unsqueeze(1), lam,
        )  # fmt: skip

    want_critic, want_cost, want_actor = [], [], []
    for i, ag in enumerate(agents):
        cc = [ag.cost_critics[c] for c in ag.constraints]
        cct = [ag.cost_critics_target[c] for c in ag.constraints]

        def sample(
            o: torch.Tensor, e: torch.Tensor, ag: LagrangianAgent = ag
        ) -> tuple[torch.Tensor, torch.Tensor | None]:
            mean, log_std = ag.actor(o)
            return squashed_sample(mean, log_std, e)

        with torch.no_grad():
            a2, logp2 = sample(next_obs[i], noise[0, i])
            q_next = torch.minimum(ag.qf1_target(next_obs[i], a2), ag.qf2_target(next_obs[i], a2))
            y = cfg.reward_scale * rew[i] + cfg.gamma * (1 - done[i]) * (q_next - alpha[i] * logp2)
            a2c, _ = sample(next_obs[i], noise[1, i])
            qc_next = torch.stack([q(next_obs[i], a2c) for q in cct])
            yc = cost[i] + cfg.gamma_safe * (1 - done[i]) * qc_next
        qs = (ag.qf1, ag.qf2)
        critic_loss = sum((q(obs[i], act[i]) - y).pow(2).mean() for q in qs)
        want_critic += [torch.autograd.grad(critic_loss, list(q.parameters()), retain_graph=True)
                        for q in qs]  # fmt: skip
        qc = torch.stack([q(obs[i], act[i]) for q in cc])
        cost_loss = (qc - yc).pow(2).mean(1).sum()
        want_cost += [torch.autograd.grad(cost_loss, list(q.parameters()), retain_graph=True)
                      for q in cc]  # fmt: skip
        a_pi, logp = sample(obs[i], noise[2, i])
        q_pi = torch.minimum(ag.qf1(obs[i], a_pi), ag.qf2(obs[i], a_pi))
        qc_pi = torch.stack([q(obs[i], a_pi) for q in cc], dim=1)
        actor_loss = (alpha[i] * logp - q_pi + qc_pi @ lam[i]).mean() / (1 + lam[i].sum())
        want_actor.append(torch.autograd.grad(actor_loss, list(ag.actor.parameters())))

    _check(got_critic, [q for ag in agents for q in (ag.qf1, ag.qf2)], want_critic)
    _check(got_cost, [ag.cost_critics[c] for ag in agents for c in ag.constraints], want_cost)
    _check(got_actor, [ag.actor for ag in agents], want_actor)


# -- a seed in a group against that seed alone -----------------------------------------------


def _assert_states_close(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, v in want.items():
        if k.startswith(("rng.", "counters.", "lagrange.")) or not v.is_floating_point():
            assert torch.equal(got[k], v), k
        else:
            torch.testing.assert_close(got[k], v, **TOL, msg=k)


def test_seed_i_of_a_group_of_three_updates_as_that_seed_alone() -> None:
    group = LagrangianGroup(_configs())
    lone = [LagrangianAgent(c) for c in _configs()]
    _set_multipliers(group.agents)
    _set_multipliers(lone)
    for i, a in enumerate(lone):
        _assert_states_close(group.state_dict(i), a.state_dict())
    replays = [_replays(CFG, 50 + i) for i in range(len(SEEDS))]
    tasks, costs = [t for t, _ in replays], [c for _, c in replays]
    got = group.train_on(tasks, costs, 3, 16, [np.random.default_rng(i) for i in range(3)])
    rng = np.random.default_rng(9)
    batches = [(t.sample(16, rng), c.sample(16, rng)) for t, c in replays]
    stepped = group.update([b[0] for b in batches], [b[1] for b in batches])
    for i, a in enumerate(lone):
        want = a.train_on(*replays[i], 3, 16, np.random.default_rng(i))
        assert got[i] == pytest.approx(want, rel=1e-5, abs=1e-6)
        assert stepped[i] == pytest.approx(a.update(*batches[i]), rel=1e-5, abs=1e-6)
        _assert_states_close(group.state_dict(i), a.state_dict())
    s0, s1 = group.state_dict(0), group.state_dict(1)
    assert not torch.equal(
        s0["cost_critics.tank.net.2.weight"], s1["cost_critics.tank.net.2.weight"]
    )
    assert group.counters()[2] == {"updates": 4, "risk_updates": 0, "version": 5}
    with pytest.raises(RuntimeError, match="LagrangianGroup"):
        group.agent(0).update(*batches[0])


def test_a_group_seed_resumes_alone_and_the_group_refuses_mismatches() -> None:
    group = LagrangianGroup(_configs())
    replays = [_replays(CFG, 50 + i) for i in range(len(SEEDS))]
    group.train_on([t for t, _ in replays], [c for _, c in replays], 2, 16)
    alone = LagrangianAgent(_configs()[1])
    alone.load_state_dict(group.state_dict(1))
    for k, v in group.state_dict(1).items():
        assert torch.equal(alone.state_dict()[k], v), k
    with pytest.raises(ValueError, match="hidden"):
        LagrangianGroup([CFG, dataclasses.replace(CFG, hidden=16, seed=1)])
    scaled = dataclasses.replace(CFG, obs_scale=(2.0,) * CFG.obs_dim)
    with pytest.raises(ValueError, match="observation views"):
        group.load_state_dict(2, LagrangianAgent(scaled).state_dict())
    with pytest.raises(ValueError, match="CostReplay"):
        group.train_on([t for t, _ in replays], [t for t, _ in replays], 1)
    with pytest.raises(ValueError, match="cost has shape"):
        batch = replays[0][1].sample(8, np.random.default_rng(0))
        LagrangianAgent(CFG).update(replays[0][0].sample(8, np.random.default_rng(0)),
                                    {**batch, "cost": batch["cost"][:, 0]})  # fmt: skip


# -- the whole step against the sequential autograd update -----------------------------------


class _Sequential:
    """The SAC-Lagrangian update with torch autograd and torch.optim.Adam, one network at a
    time, from copies of an agent's initial state (what the stacked step must equal)."""

    def __init__(self, agent: LagrangianAgent) -> None:
        self.cfg, self.agent = agent.config, agent
        names = ("actor", "qf1", "qf2", "cost_critics", "qf1_target", "qf2_target")
        self.nets = {n: copy.deepcopy(getattr(agent, n)) for n in names}
        self.nets["cost_critics_target"] = copy.deepcopy(agent.cost_critics_target)
        self.log_alpha = agent.log_alpha.detach().clone().requires_grad_(True)
        n = self.nets

        def adam(*params: torch.Tensor) -> torch.optim.Adam:
            return torch.optim.Adam(list(params), lr=self.cfg.lr, foreach=False, fused=False)

        self.opt = {
            "critic": adam(*n["qf1"].parameters(), *n["qf2"].parameters()),
            "cost": adam(*n["cost_critics"].parameters()),
            "actor": adam(*n["actor"].parameters()),
            "alpha": adam(self.log_alpha),
        }
        self.gen = torch.Generator().set_state(agent._learn_gen.get_state())

    def _step(self, name: str, loss: torch.Tensor, params: list[torch.Tensor]) -> None:
        grads = torch.autograd.grad(loss, params)
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        self.opt[name].step()

    def _costs(
        self, critics: torch.nn.ModuleDict, o: torch.Tensor, a: torch.Tensor
    ) -> torch.Tensor:
        return torch.stack([critics[k](o, a) for k in self.agent.constraints], dim=1)

    def update(self, task: dict, cost: dict) -> dict[str, float]:
        cfg, n, gen = self.cfg, self.nets, self.gen
        t = {k: torch.as_tensor(v) for k, v in task.items()}
        c = {k: torch.as_tensor(v) for k, v in cost.items()}
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a2, logp2 = n["actor"].sample(t["next_obs"], gen)
            q_next = torch.minimum(
                n["qf1_target"](t["next_obs"], a2), n["qf2_target"](t["next_obs"], a2)
            )
            y = cfg.reward_scale * t["reward"] + cfg.gamma * (1 - t["done"]) * (
                q_next - alpha * logp2
            )
        q1, q2 = n["qf1"](t["obs"], t["action"]), n["qf2"](t["obs"], t["action"])
        critic_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self._step("critic", critic_loss, [*n["qf1"].parameters(), *n["qf2"].parameters()])
        with torch.no_grad():
            a2c, _ = n["actor"].sample(c["next_obs"], gen)
            qc_next = self._costs(n["cost_critics_target"], c["next_obs"], a2c)
            yc = c["cost"] + cfg.gamma_safe * (1 - c["done"]).unsqueeze(1) * qc_next
        qc = self._costs(n["cost_critics"], c["obs"], c["action"])
        cost_loss = (qc - yc).pow(2).mean(0).sum()
        self._step("cost", cost_loss, list(n["cost_critics"].parameters()))
        lam = torch.as_tensor(self.agent.multipliers, dtype=torch.float32)
        a_pi, logp = n["actor"].sample(t["obs"], gen)
        q_pi = torch.minimum(n["qf1"](t["obs"], a_pi), n["qf2"](t["obs"], a_pi))
        qc_pi = self._costs(n["cost_critics"], t["obs"], a_pi)
        actor_loss = (alpha * logp - q_pi + qc_pi @ lam).mean() / (1 + lam.sum())
        self._step("actor", actor_loss, list(n["actor"].parameters()))
        alpha_loss = -(self.log_alpha * (logp.detach() + cfg.target_entropy)).mean()
        self._step("alpha", alpha_loss, [self.log_alpha])
        with torch.no_grad():
            for tgt, src in (("qf1_target", "qf1"), ("qf2_target", "qf2"),
                             ("cost_critics_target", "cost_critics")):  # fmt: skip
                for pt, ps in zip(n[tgt].parameters(), n[src].parameters(), strict=True):
                    pt.lerp_(ps, cfg.tau)
        metrics = {"critic_loss": critic_loss, "cost_critic_loss": cost_loss,
                   "actor_loss": actor_loss, "alpha_loss": alpha_loss}  # fmt: skip
        return {k: float(v.detach()) for k, v in metrics.items()}


def test_the_stacked_step_equals_the_sequential_autograd_update() -> None:
    agent = LagrangianAgent(CFG)
    _set_multipliers([agent])
    ref = _Sequential(agent)
    task, cost = _replays(CFG, 4)
    rng = np.random.default_rng(2)
    for cost_size in (16, 16, 8):  # the two batches need not be of one size
        tb, cb = task.sample(16, rng), cost.sample(cost_size, rng)
        got, want = agent.update(tb, cb), ref.update(tb, cb)
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    for name, module in ref.nets.items():
        for k, v in module.state_dict().items():
            torch.testing.assert_close(
                getattr(agent, name).state_dict()[k], v, **TOL, msg=f"{name}.{k}"
            )
    torch.testing.assert_close(agent.log_alpha.detach(), ref.log_alpha.detach())
    # The same noise stream, consumed in the same amounts.
    assert torch.equal(agent._learn_gen.get_state(), ref.gen.get_state())
    # The Adam moments too (the checkpoint's optim.* entries).
    w = ref.nets["cost_critics"]["flow"].net[2].weight
    torch.testing.assert_close(
        agent.state_dict()["optim.cost_critic.cost_critics.flow.net.2.weight.exp_avg_sq"],
        ref.opt["cost"].state[w]["exp_avg_sq"],
        rtol=1e-5,
        atol=1e-9,
    )

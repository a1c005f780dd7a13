"""LearnerActor with a real local Ray: fragments in, updates, versioned weights out."""

from __future__ import annotations

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from actors.agents import maze_agent_config  # noqa: E402
from actors.rollout import remote_rollout_actor  # noqa: E402
from learner import load_checkpoint, save_checkpoint  # noqa: E402
from learner.actor import LearnerActor, remote_learner_actor  # noqa: E402


@pytest.fixture(scope="module")
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


def _fake_fragment(n: int, seed: int, violations: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 9)).astype(np.float32)
    nxt = rng.normal(size=(n, 9)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)
    cost = np.zeros(n, np.float32)
    cost[:violations] = 1.0
    done = cost.copy()
    task = {
        "obs": obs,
        "action": act,
        "reward": rng.normal(size=n).astype(np.float32),
        "next_obs": nxt,
        "done": done,
    }
    risk = {"obs": obs, "action": act, "cost": cost, "next_obs": nxt, "done": done}
    return {"task": task, "risk": risk, "steps": n}


@pytest.mark.slow
def test_learner_trains_publishes_and_actors_pick_up_weights(ray_local):
    cfg = maze_agent_config(0, batch_size=32, hidden=32)
    learner = remote_learner_actor(num_cpus=1).remote([cfg.to_dict()])
    actor = remote_rollout_actor(num_cpus=1).remote(cfg.to_dict(), "agnostic", 0, 0)
    try:
        v0, ref0 = ray.get(learner.publish.remote(0))
        assert v0 == 0 and isinstance(ref0, ray.ObjectRef)
        # Same version -> the same object (one ray.put per version).
        assert ray.get(learner.publish.remote(0))[1] == ref0
        assert ray.get(actor.set_weights.remote(ref0, v0)) == 0

        frag = ray.get(actor.collect.remote(20))
        obs = frag["task"]["obs"][:1]
        before = ray.get(actor.act.remote(obs[0]))[0]
        # A real fragment by reference (the learner pulls it) and a fake one by value.
        assert ray.get(learner.add_fragment.remote(0, actor.collect.remote(20))) == 20
        assert ray.get(learner.add_fragment.remote(0, _fake_fragment(30, 1))) == 50

        [m] = ray.get(learner.train.remote(5))
        assert m["updates"] == 5 and m["version"] == 5
        assert np.isfinite(m["critic_loss"]) and np.isfinite(m["risk_loss"])
        assert m["update_ms"] > 0  # the learner's own time per update
        v1, ref1 = ray.get(learner.publish.remote(0))
        assert v1 == 5 and ref1 != ref0
        assert ray.get(actor.set_weights.remote(ref1, v1)) == 5
        after = ray.get(actor.act.remote(obs[0]))[0]
        assert not np.allclose(before, after)
        # An actor ignores a stale version.
        assert ray.get(actor.set_weights.remote(ref0, v0)) == 5
        assert ray.get(actor.collect.remote(3))["version"] == 5

        c = ray.get(learner.counters.remote(0))
        assert c["env_steps"] == 50 and c["fragments"] == 2 and c["task_replay_size"] == 50
    finally:
        ray.kill(actor)
        ray.kill(learner)


def test_learner_state_round_trips_through_a_checkpoint(tmp_path):
    # Plain class, no Ray needed for state(); publish is not called.
    cfg = maze_agent_config(0, batch_size=16, hidden=16)
    a = LearnerActor([cfg])
    a.add_fragment(0, _fake_fragment(40, 2))
    a.train(3)
    state = a.state(0)
    assert state["counters"]["updates"] == 3 and state["counters"]["env_steps"] == 40
    assert state["task_replay"]["obs"].shape == (40, 9)

    b = LearnerActor([cfg])
    counters = b.load_state(0, state["agent"], state["task_replay"], state["risk_replay"], 40)
    assert counters["updates"] == 3 and counters["risk_replay_size"] == 40
    assert b.agent.get_weights(0).keys() == a.agent.get_weights(0).keys()
    for k, v in a.agent.get_weights(0).items():
        np.testing.assert_array_equal(b.agent.get_weights(0)[k], v)
    save_checkpoint(tmp_path / "ck", b.agent.agent(0), {"counters": counters})
    agent, meta = load_checkpoint(tmp_path / "ck", expected_config=cfg)
    assert meta["counters"]["updates"] == 3 and agent.updates == 3


def test_pretrain_on_risk_arrays_and_validation():
    cfg = maze_agent_config(0, batch_size=16, hidden=16)
    a = LearnerActor([cfg])
    risk = _fake_fragment(50, 3, violations=5)["risk"]
    [m] = a.pretrain(risk, 4)
    assert m["risk_updates"] == 4 and m["updates"] == 0 and np.isfinite(m["risk_loss"])
    assert len(a.replays[0][1]) == 0  # offline data stays out of the online replay
    with pytest.raises(ValueError, match="empty"):
        a.train(1)
    with pytest.raises(ValueError, match="task but"):
        f = _fake_fragment(5, 4)
        f["risk"] = _fake_fragment(4, 4)["risk"]
        a.add_fragment(0, f)


def test_a_single_config_is_refused_with_what_to_pass():
    cfg = maze_agent_config(0, batch_size=16, hidden=16)
    for one in (cfg, cfg.to_dict()):
        with pytest.raises(TypeError, match=r"pass \[config\]"):
            LearnerActor(one)
    with pytest.raises(ValueError, match="at least one"):
        LearnerActor([])

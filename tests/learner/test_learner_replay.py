"""Replay buffers: what goes where (SAFE_RL.md), ring semantics, violation share, state."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learner import AgentConfig, RiskReplay, TaskReplay, make_replays, split_transition

OBS, ACT = 3, 2


def _fragment(n: int, rng: np.random.Generator, violation_rate: float = 0.0) -> dict:
    cost = (rng.random(n) < violation_rate).astype(np.float32)
    return {
        "obs": rng.normal(size=(n, OBS)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
        "cost": cost,
        "next_obs": rng.normal(size=(n, OBS)).astype(np.float32),
        "done": cost,
    }


def test_split_transition_puts_proposed_action_in_task_and_executed_in_risk() -> None:
    obs, next_obs = np.arange(3.0), np.arange(3.0) + 1
    proposed, executed = np.array([0.9, -0.9]), np.array([-0.1, 0.2])
    task, risk = split_transition(obs, proposed, executed, -1.5, 1.0, next_obs, True)

    task_buf, risk_buf = TaskReplay(OBS, ACT, 4), RiskReplay(OBS, ACT, 4)
    task_buf.add_batch(task)
    risk_buf.add_batch(risk)
    t = task_buf.sample(1, np.random.default_rng(0))
    r = risk_buf.sample(1, np.random.default_rng(0))
    np.testing.assert_array_equal(t["action"][0], proposed.astype(np.float32))
    np.testing.assert_array_equal(r["action"][0], executed.astype(np.float32))
    assert t["reward"][0] == -1.5 and "cost" not in t
    assert r["cost"][0] == 1.0 and "reward" not in r
    assert t["done"][0] == r["done"][0] == 1.0
    np.testing.assert_array_equal(t["next_obs"][0], next_obs.astype(np.float32))


def test_split_transition_on_a_fragment_keeps_truncation_out_of_done() -> None:
    n = 5
    rng = np.random.default_rng(1)
    terminated = np.array([False, False, True, False, False])  # step 4 was a time limit
    task, risk = split_transition(
        rng.normal(size=(n, OBS)),
        rng.uniform(-1, 1, (n, ACT)),
        rng.uniform(-1, 1, (n, ACT)),
        rng.normal(size=n),
        terminated.astype(float),
        rng.normal(size=(n, OBS)),
        terminated,
    )
    assert task["obs"].shape == (n, OBS) and risk["action"].shape == (n, ACT)
    np.testing.assert_array_equal(task["done"], [0, 0, 1, 0, 0])
    buf = TaskReplay(OBS, ACT, 10)
    buf.add_batch(task)
    assert len(buf) == n


def test_single_add_and_ring_overwrite_keep_the_newest() -> None:
    buf = TaskReplay(1, 1, capacity=3)
    for i in range(5):
        buf.add([i], [0.0], float(i), [i + 1], False)
    assert len(buf) == 3
    state = buf.state_dict()
    assert sorted(state["obs"][:, 0].tolist()) == [2.0, 3.0, 4.0]
    assert int(state["ptr"]) == 5 % 3


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=9), max_size=12), st.integers(1, 8))
def test_ring_matches_a_list_model(sizes: list[int], capacity: int) -> None:
    buf, model, counter = TaskReplay(1, 1, capacity), [], 0
    for n in sizes:
        values = np.arange(counter, counter + n, dtype=np.float32)
        counter += n
        buf.add_batch(
            {
                "obs": values[:, None],
                "action": values[:, None],
                "reward": values,
                "next_obs": values[:, None],
                "done": np.zeros(n),
            }
        )
        model = (model + values.tolist())[-capacity:]
    assert len(buf) == len(model)
    assert sorted(buf.state_dict()["reward"].tolist()) == sorted(model)


def test_risk_batches_hold_the_violation_fraction() -> None:
    rng = np.random.default_rng(0)
    buf = RiskReplay(OBS, ACT, 20_000, violation_fraction=0.3)
    buf.add_batch(_fragment(10_000, rng, violation_rate=0.02))
    base_rate = buf.num_violations / len(buf)
    batches = [buf.sample(256, rng) for _ in range(200)]
    share = np.mean([np.mean(b["cost"] > 0) for b in batches])
    # round(0.3*256) forced draws plus the base rate among the uniform rest.
    expected = 77 / 256 + (179 / 256) * base_rate
    assert abs(share - expected) < 0.01
    assert share > 0.29  # far above what uniform sampling (2 %) would give
    assert batches[0]["obs"].shape == (256, OBS) and batches[0]["action"].shape == (256, ACT)


def test_risk_sampling_is_uniform_without_violations() -> None:
    rng = np.random.default_rng(0)
    buf = RiskReplay(OBS, ACT, 100)
    buf.add_batch(_fragment(50, rng, violation_rate=0.0))
    batch = buf.sample(64, rng)
    assert batch["cost"].shape == (64,) and not np.any(batch["cost"])


def test_overwritten_violations_are_no_longer_drawn() -> None:
    rng = np.random.default_rng(0)
    buf = RiskReplay(OBS, ACT, 10)
    buf.add_batch(_fragment(10, rng, violation_rate=1.0))
    assert buf.num_violations == 10 and np.all(buf.sample(32, rng)["cost"] == 1)
    buf.add_batch(_fragment(10, rng, violation_rate=0.0))
    assert buf.num_violations == 0 and not np.any(buf.sample(32, rng)["cost"])


@pytest.mark.parametrize("cls", [TaskReplay, RiskReplay])
def test_state_dict_round_trip_is_exact(cls: type) -> None:
    rng = np.random.default_rng(3)
    buf = cls(OBS, ACT, 40)
    frag = _fragment(55, rng, violation_rate=0.1)  # wraps around once
    if cls is TaskReplay:
        frag["reward"] = frag.pop("cost")
    buf.add_batch(frag)
    state = buf.state_dict()
    assert all(isinstance(v, np.ndarray) for v in state.values())

    other = cls(OBS, ACT, 40)
    other.load_state_dict(state)
    for k, v in state.items():
        np.testing.assert_array_equal(other.state_dict()[k], v)
    a = buf.sample(128, np.random.default_rng(9))
    b = other.sample(128, np.random.default_rng(9))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # The ring position came along: the next write lands in the same slot.
    one = {k: v[:1] for k, v in frag.items()}
    buf.add_batch(one)
    other.add_batch(one)
    for k, v in buf.state_dict().items():
        np.testing.assert_array_equal(other.state_dict()[k], v)


def test_load_state_dict_refuses_another_capacity() -> None:
    buf = TaskReplay(OBS, ACT, 8)
    with pytest.raises(ValueError, match="capacity"):
        TaskReplay(OBS, ACT, 16).load_state_dict(buf.state_dict())


def test_bad_fragments_are_refused() -> None:
    buf = RiskReplay(OBS, ACT, 8)
    frag = _fragment(4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="'action' has shape"):
        buf.add_batch({**frag, "action": frag["action"][:, :1]})
    with pytest.raises(ValueError, match="missing \\['cost'\\]"):
        buf.add_batch({k: v for k, v in frag.items() if k != "cost"})
    bad = frag["obs"].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        buf.add_batch({**frag, "obs": bad})
    assert len(buf) == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1, np.random.default_rng(0))


def test_make_replays_uses_the_config() -> None:
    cfg = AgentConfig(task_replay_capacity=11, risk_replay_capacity=7, violation_fraction=0.5)
    task, risk = make_replays(cfg)
    assert (task.capacity, risk.capacity, risk.violation_fraction) == (11, 7, 0.5)
    assert task.fields == ("obs", "action", "reward", "next_obs", "done")
    assert risk.fields == ("obs", "action", "cost", "next_obs", "done")

"""Relabelling math and the behaviour policy, without Ray: the tank summary against the real
EnergyTank, the valid mask, the served-config rule, the policy's bounds and determinism."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maze.config import ExperimentConfig
from maze.env import ACTION_HIGH, ACTION_LOW
from maze.scene import MazeLayout
from offline_data.behaviour import BehaviourParams, BehaviourPolicy, Mode
from offline_data.labels import (
    budget_violations,
    check_served,
    cost_and_valid,
    fixed_twin,
    tank_summary,
)
from passivity import EnergyTank, TankMode, TankParams

DT = 0.001


def _tank_reference(steps: list[np.ndarray], e_up: float, e_low: float):
    """Tick-by-tick monitor tank: per step (any budget violation, energy after, closest
    approach of ``E + dE`` to ``E_low``)."""
    tank = EnergyTank(TankParams(e_up, e_low, -0.5), TankMode.MONITOR)
    out = []
    for powers in steps:
        viol, margin = False, np.inf
        for p in powers:
            margin = min(margin, abs(tank.energy - float(p) * DT - e_low))
            viol |= tank.tick(float(p), float(p), DT).budget_violation
        out.append((viol, tank.energy, margin))
    return out


powers = st.lists(st.floats(-40.0, 60.0, allow_nan=False), min_size=1, max_size=40)


@settings(max_examples=150, deadline=None)
@given(
    episodes=st.lists(st.lists(powers, min_size=1, max_size=12), min_size=1, max_size=4),
    e_up=st.floats(0.05, 10.0),
    e_low=st.floats(0.0, 0.04),
)
@pytest.mark.slow
def test_summary_reintegration_equals_the_tick_by_tick_tank(episodes, e_up, e_low):
    steps, episode = [], []
    for e, ep in enumerate(episodes):
        for powers_ in ep:
            steps.append(np.array(powers_))
            episode.append(e)
    summaries = np.array([tank_summary(p, DT) for p in steps])
    viol, energy = budget_violations(np.array(episode), *summaries.T, e_up=e_up, e_low=e_low)
    expect = []
    for e in range(len(episodes)):
        expect += _tank_reference(
            [s for s, k in zip(steps, episode, strict=True) if k == e], e_up, e_low
        )
    exp_viol = np.array([v for v, _, _ in expect])
    exp_energy = np.array([x for _, x, _ in expect])
    margin = np.array([m for _, _, m in expect])
    np.testing.assert_allclose(energy, exp_energy, rtol=0, atol=1e-9)
    # The labels agree except where a tick lands within float rounding of the bound.
    mismatch = viol != exp_viol
    assert np.all(margin[mismatch] < 1e-9), (viol, exp_viol, margin)


def test_summary_of_a_known_step():
    # Increments d = -p dt: +1, -3, +1, -2 mJ -> prefix 1, -2, -1, -3.
    net, peak, trough, drawdown = tank_summary(np.array([-1.0, 3.0, -1.0, 2.0]), DT)
    assert net == pytest.approx(-0.003)
    assert peak == pytest.approx(0.001)
    assert trough == pytest.approx(-0.003)
    assert drawdown == pytest.approx(0.004)
    with pytest.raises(ValueError, match="non-empty"):
        tank_summary(np.array([]), DT)


def test_budget_drawdown_fires_even_on_a_full_tank():
    # The step first returns energy (lost at the cap) and then drains more than the budget.
    p = np.concatenate((np.full(100, -50.0), np.full(100, 45.0)))  # +5 J (capped), -4.5 J
    s = np.array([tank_summary(p, DT)])
    viol4, e4 = budget_violations(np.array([0]), *s.T, e_up=4.0)
    viol6, e6 = budget_violations(np.array([0]), *s.T, e_up=6.0)
    assert viol4[0] and e4[0] == pytest.approx(-0.5)
    assert not viol6[0] and e6[0] == pytest.approx(1.5)


def test_cost_and_valid_stops_each_episode_at_its_first_cost():
    episode = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
    viol = {
        "force": np.array([0, 0, 0, 1, 0, 0, 1, 0, 0], bool),
        "tank": np.array([0, 1, 1, 0, 0, 0, 0, 0, 0], bool),
        "flow": np.array([1, 0, 0, 0, 0, 1, 0, 0, 1], bool),
    }
    cost, valid = cost_and_valid(episode, viol, frozenset({"force"}))
    assert cost.tolist() == viol["force"].tolist()
    assert valid.all()
    cost, valid = cost_and_valid(episode, viol, frozenset({"force", "tank"}))
    assert valid.tolist() == [1, 1, 0, 0, 1, 1, 1, 1, 1]
    cost, valid = cost_and_valid(episode, viol, frozenset({"force", "tank", "flow"}))
    assert valid.tolist() == [1, 0, 0, 0, 1, 1, 0, 1, 1]
    assert (cost & valid).tolist() == [1, 0, 0, 0, 0, 1, 0, 0, 1]


def test_served_configurations():
    collection = ExperimentConfig.parse("agnostic")
    for name in ("agnostic", "eb4", "eb10", "eb8-ef3", "eb6-ef5", "eb2.5-ef0.5"):
        check_served(ExperimentConfig.parse(name), collection)
    check_served(ExperimentConfig.parse({"force_limit": 30.0}), collection)
    with pytest.raises(ValueError, match="above the collection"):
        check_served(ExperimentConfig.parse({"force_limit": 50.0}), collection)
    with pytest.raises(ValueError, match="does not enforce the force"):
        check_served(ExperimentConfig.parse({"enforce": ["tank"]}), collection)


def test_behaviour_params_validate_and_round_trip():
    p = BehaviourParams(p_random=1, p_wall=2, p_jump=1, segment_steps=(2, 4))
    assert BehaviourParams.from_dict(p.to_dict()) == p
    np.testing.assert_allclose(p.mode_probabilities, [0.25, 0.5, 0.25])
    for bad in (
        {"p_wall": -1.0},
        {"p_random": 0, "p_wall": 0, "p_jump": 0},
        {"segment_steps": (0, 3)},
        {"wall_step": (0.0, 0.05)},
        {"wall_stiffness": (100.0, 900.0)},
        {"jump_probability": 1.5},
        {"jump_turn": (0.0, 4.0)},
    ):
        with pytest.raises(ValueError):
            BehaviourParams(**bad)
    with pytest.raises(ValueError, match="unknown behaviour"):
        BehaviourParams.from_dict({"p_walls": 0.1})


def test_policy_actions_are_in_bounds_deterministic_and_mix_modes():
    layout = MazeLayout()
    obs = np.zeros(9, dtype=np.float32)
    rng = np.random.default_rng(0)

    def run(seed):
        pol = BehaviourPolicy(layout, rng=np.random.default_rng(seed))
        actions, modes = [], []
        for i in range(400):
            if i % 50 == 0:
                pol.reset()
            o = obs.copy()
            o[6:8] = layout.to_world(rng.uniform([-0.15, -0.12], [0.15, 0.12]))
            actions.append(pol(o))
            modes.append(pol.mode)
        return np.array(actions), modes

    a, modes = run(1)
    assert a.dtype == np.float32
    assert np.all(a >= ACTION_LOW) and np.all(a <= ACTION_HIGH)
    assert set(modes) == set(Mode)
    rng = np.random.default_rng(0)
    b, _ = run(1)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    c, _ = run(2)
    assert not np.array_equal(a, c)


def test_wall_seeking_points_at_the_nearest_wall():
    layout = MazeLayout()
    pol = BehaviourPolicy(
        layout, BehaviourParams(p_random=0, p_wall=1, p_jump=0), rng=np.random.default_rng(0)
    )
    # Near the south wall of lane A: push in -y, with a stiffness along the motion >= 800.
    dist, direction = pol.nearest_wall(np.array([0.0, -0.11]))
    assert dist == pytest.approx(layout.half_y - 0.11)
    np.testing.assert_allclose(direction, [0.0, -1.0], atol=1e-12)
    obs = np.zeros(9, dtype=np.float32)
    obs[6:8] = layout.to_world([0.0, -0.11])
    action = pol(obs)
    assert action[0] == pytest.approx(0.0, abs=1e-7) and action[1] < 0
    assert action[2] >= 800
    # Just above the centre divider (lane B side): push in -y onto the divider.
    _, direction = pol.nearest_wall(np.array([-0.05, 0.012]))
    np.testing.assert_allclose(direction, [0.0, -1.0], atol=1e-12)


@pytest.mark.parametrize("name", ["ad8", "ad8-ef7", "ad2.5-ef0.5"])
def test_adaptive_configs_are_refused_by_name(name):
    collection = ExperimentConfig.parse("agnostic")
    cfg = ExperimentConfig.parse(name)
    twin = "eb" + name[2:]
    assert fixed_twin(cfg) == twin
    check_served(ExperimentConfig.parse(twin), collection)  # the fixed twin is served
    with pytest.raises(ValueError) as err:
        check_served(cfg, collection)
    msg = str(err.value)
    assert f"config {name!r} has a self-adaptive energy tank" in msg
    assert "serve agnostic, eb<B> and eb<B>-ef<F>" in msg and "not ad<B> or ad<B>-ef<F>" in msg
    assert f"the fixed twin {twin!r} would give wrong labels" in msg
    assert "--pretrain-data none" in msg


def test_adaptive_dict_config_is_refused():
    collection = ExperimentConfig.parse("agnostic")
    cfg = ExperimentConfig.parse({"e_up": 8.0, "edot_low": -0.7, "adaptive": {}})
    assert fixed_twin(cfg) is None
    with pytest.raises(ValueError, match="config 'custom' has a self-adaptive energy tank"):
        check_served(cfg, collection)
    # The same dict without "adaptive" is a fixed tank, and served.
    check_served(ExperimentConfig.parse({"e_up": 8.0, "edot_low": -0.7}), collection)
    assert fixed_twin(ExperimentConfig.parse("eb8")) is None

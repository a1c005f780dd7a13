"""The guarantee of docs/design/ADAPTIVE_TANK.md, checked in the real scene from the per-tick trace.

Filter mode with the self-adaptive tank: the working tank within ``[E_low, level]`` at every
tick, the applied spring power within the adapted flow limit, the level and the flow limit within
the outer tank, and the net controller work ``sum(tau . qdot) dt`` (from the applied joint
torques) at most the OUTER budget ``B - E_low`` plus the tolerance of
tests/maze/test_passivity_guarantee.py, and within one decision at most that decision's level.
Monitor mode: the same sequences make the adapted constraints fire.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maze.env import ACTION_HIGH, ACTION_LOW, PassiveMazeEnv

TOL = 2e-3  # J: integration tolerance, as for the fixed tank

action = st.tuples(
    st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(300, 1000), st.floats(300, 1000)
).map(np.array)
# Adversarial moves: corners of the action box (maximal jumps, reversals, wall rams, releases).
corner = st.tuples(
    *(st.sampled_from([lo, hi]) for lo, hi in zip(ACTION_LOW, ACTION_HIGH, strict=True))
).map(np.array)
sequences = st.lists(st.one_of(action, corner), min_size=3, max_size=25)

# A small outer budget, so that sequences empty it; a free-space level below what one 60-tick
# decision at the free-space flow limit (0.25 W x 60 ms = 15 mJ) could take, so that the level
# acts too; low contact thresholds, so that touches loosen the tank.
CONFIG = {
    "e_up": 0.08,
    "edot_low": -0.5,
    "enforce": [],
    "adaptive": {"level_free": 0.012, "force_free": 0.5, "force_contact": 2.0},
}
ADVERSARIAL = [np.array([0.03 * (-1) ** i, 0.03, 1000 if i % 2 else 300, 1000]) for i in range(80)]
_ENVS: dict = {}


def _env(mode: str) -> PassiveMazeEnv:
    if mode not in _ENVS:
        _ENVS[mode] = PassiveMazeEnv(
            CONFIG, tank_mode=mode, trace=True, ticks_per_step=60, max_steps=10_000
        )
    return _ENVS[mode]


def _run(mode, actions, seed, wall_start):
    env = _env(mode)
    lay = env.layout
    options = None
    if wall_start:  # start touching the south wall of lane A
        options = {"start": np.array([*lay.to_world([-0.05, -0.118]), lay.tip_z])}
    _, info = env.reset(seed=seed, options=options)
    e0 = info["tank_energy"]
    traces, infos = [], []
    for a in actions:
        *_, terminated, _, info = env.step(a)
        traces.append(info["trace"])
        infos.append(info)
        if terminated:
            break
    return env, e0, traces, infos


def _check_filter(env, e0, traces, infos):
    outer, rule = env.config.tank, env.config.adaptive
    assert e0 == pytest.approx(outer.e_up, abs=1e-12)  # it starts with the whole budget
    work_total = 0.0
    for tr, info in zip(traces, infos, strict=True):
        level, limit = tr["tank_level"], tr["tank_flow_limit"]
        assert np.all((rule.level_free <= level) & (level <= outer.e_up))
        assert np.all((outer.edot_low <= limit) & (limit <= rule.edot_free))
        assert np.all(tr["tank_energy"] >= outer.e_low - 1e-12)
        assert np.all(tr["tank_energy"] <= level + 1e-12)
        assert np.all(tr["spring_power"] <= -limit + 1e-9)
        assert np.all((tr["alpha"] >= 0) & (tr["alpha"] <= 1))
        work = np.cumsum(np.einsum("ij,ij->i", tr["tau"], tr["qvel"])) * env.dt
        assert work.max() <= level[0] - outer.e_low + TOL  # one decision: its level
        assert work_total + work.max() <= outer.e_up - outer.e_low + TOL  # the episode: B
        work_total += work[-1]
        assert outer.e_low <= info["tank_working"] <= info["tank_level"]
        assert info["tank_energy"] <= outer.e_up + 1e-12
        assert info["tank_level"] == level[0] and info["tank_flow_limit"] == limit[0]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sequences, st.integers(0, 1000), st.booleans())
def test_filter_mode_guarantee_against_the_outer_budget(actions, seed, wall_start):
    _check_filter(*_run("filter", actions, seed, wall_start))


def test_adversarial_sequence_empties_the_outer_budget_and_stays_passive():
    ram = [np.array([0.0, -0.03, 1000, 1000])] * 3  # into the wall first: contact
    env, e0, traces, infos = _run("filter", ram + ADVERSARIAL, 0, True)
    _check_filter(env, e0, traces, infos)
    levels = np.array([i["tank_level"] for i in infos])
    assert levels.min() == env.config.adaptive.level_free  # free space: tight
    assert levels.max() == env.config.tank.e_up  # in contact: the outer tank
    assert infos[-1]["tank_energy"] < 0.005  # the whole outer budget was used
    assert min(tr["alpha"].min() for tr in traces) < 1.0  # and the layer acted


def test_monitor_mode_fires_the_adapted_constraints():
    env = _env("monitor")
    env.reset(seed=0)
    fired = {"tank": False, "flow": False}
    for a in ADVERSARIAL[:20]:
        *_, info = env.step(a)
        for k in fired:
            fired[k] |= bool(info["violations"][k])
    assert fired == {"tank": True, "flow": True}


@pytest.mark.parametrize("mode", ["filter", "monitor"])
def test_adaptive_tank_with_the_outer_values_is_the_fixed_tank(mode):
    """A rule whose free-space values are the outer ones never adapts anything: the run is the
    fixed tank's, tick by tick (returned energy banked = stored, as in the fixed tank)."""
    fixed = {"e_up": 0.3, "edot_low": -0.5, "enforce": []}
    same = {**fixed, "adaptive": {"level_free": 0.3, "edot_free": -0.5}}
    envs = [PassiveMazeEnv(c, tank_mode=mode, trace=True) for c in (fixed, same)]
    for env in envs:
        env.reset(seed=2)
    for a in ADVERSARIAL[:12]:
        (o0, *_, i0), (o1, *_, i1) = (env.step(a) for env in envs)
        np.testing.assert_array_equal(o0, o1)
        for key in ("tank_energy", "tank_level", "tank_flow_limit", "tank_working"):
            assert i0[key] == i1[key]
        assert i1["tank_reserve"] == 0.0
        for key in i0["trace"]:
            np.testing.assert_array_equal(i0["trace"][key], i1["trace"][key])


def test_level_follows_contact_and_hold_keeps_it():
    env = PassiveMazeEnv("ad6-ef5", tank_mode="filter", max_steps=50)
    lay = env.layout
    start = np.array([*lay.to_world([-0.05, -0.118]), lay.tip_z])
    _, info = env.reset(seed=0, options={"start": start})
    rule, outer = env.config.adaptive, env.config.tank
    assert (info["tank_level"], info["tank_flow_limit"]) == (rule.level_free, rule.edot_free)
    assert info["tank_energy"] == outer.e_up
    assert info["tank_working"] + info["tank_reserve"] == pytest.approx(outer.e_up)
    levels = []
    for _ in range(4):  # ram the wall: contact loosens the tank
        *_, info = env.step(np.array([0.0, -0.03, 1000, 1000]))
        levels.append((info["tank_level"], info["tank_flow_limit"], info["force_max"]))
    assert any(lv == outer.e_up and fl == outer.edot_low for lv, fl, _ in levels)
    before = env.tank.params
    env.hold()
    env.run_ticks(10)
    assert env.tank.params is before  # no decision, no adaptation
    for _ in range(7):  # away from the wall, into free space: the memory decays
        *_, info = env.step(np.array([0.0, 0.02, 300, 300]))
        assert info["force_max"] < rule.force_free
    assert info["tank_level"] < rule.level_free + 0.15 and info["tank_flow_limit"] > -0.26


def test_fixed_configs_report_their_own_bounds():
    env = PassiveMazeEnv("eb6-ef5", tank_mode="filter")
    _, info = env.reset(seed=0)
    *_, info = env.step(np.array([0.02, 0.0, 800, 300]))
    assert (info["tank_level"], info["tank_flow_limit"], info["tank_reserve"]) == (6.0, -0.5, 0.0)
    assert info["tank_working"] == info["tank_energy"] == env.tank.energy

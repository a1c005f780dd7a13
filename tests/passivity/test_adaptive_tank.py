"""Unit tests of the self-adaptive tank (docs/design/ADAPTIVE_TANK.md): the adaptation rule, the
split of the budget, the banking of returned energy, the guarantee on arbitrary sequences."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from passivity import AdaptiveEnergyTank, AdaptiveTankParams, EnergyTank, TankParams

DT = 1e-3
OUTER = TankParams(2.0, 0.0, -0.5)
RULE = AdaptiveTankParams(level_free=0.1, edot_free=-0.2, force_free=2.0, force_contact=6.0)


def test_ramp_from_free_space_to_contact():
    assert [RULE.ramp(f) for f in (0.0, 2.0, 3.0, 4.0, 6.0, 50.0)] == [0, 0, 0.25, 0.5, 1, 1]
    assert RULE.ramp(float("nan")) == 0.0  # an unreadable force counts as free space (tight)


def test_limits_go_from_free_values_to_the_outer_tank():
    assert RULE.limits(0.0, OUTER) == (0.1, -0.2)
    assert RULE.limits(1.0, OUTER) == (2.0, -0.5)
    level, flow = RULE.limits(0.5, OUTER)
    assert level == pytest.approx(1.05) and flow == pytest.approx(-0.35)
    assert RULE.limits(7.0, OUTER) == (2.0, -0.5)  # clamped to the outer tank
    assert RULE.limits(-1.0, OUTER) == (0.1, -0.2)
    prev = RULE.limits(0.0, OUTER)
    for i in range(1, 101):  # monotone: looser with more contact
        cur = RULE.limits(i / 100, OUTER)
        assert cur[0] >= prev[0] and cur[1] <= prev[1]
        prev = cur


def test_contact_measure_decays_with_memory():
    tank = AdaptiveEnergyTank(OUTER, RULE, "filter")
    tank.reset(10.0)
    assert tank.contact == 1.0 and tank.params.e_up == 2.0 and tank.params.edot_low == -0.5
    seen = []
    for _ in range(3):
        tank.adapt(0.0)
        seen.append(tank.contact)
    assert seen == [0.5, 0.25, 0.125]  # memory 0.5 per decision
    tank.adapt(5.0)  # ramp 0.75 beats the memory
    assert tank.contact == 0.75


def test_reset_splits_the_full_budget():
    tank = AdaptiveEnergyTank(OUTER, RULE, "monitor")
    tank.energy, tank.reserve = 0.01, 0.3
    tank.reset()
    assert (tank.energy, tank.reserve, tank.total) == (0.1, 1.9, 2.0)
    assert tank.params == TankParams(0.1, 0.0, -0.2)


def test_lowering_moves_energy_to_the_reserve_raising_draws_from_it():
    tank = AdaptiveEnergyTank(OUTER, RULE, "filter")
    tank.reset(10.0)  # contact: level 2 J, the whole budget in the working tank
    assert (tank.energy, tank.reserve) == (2.0, 0.0)
    tank.energy = 1.5  # the spring used 0.5 J
    for _ in range(60):  # back in free space: the contact memory decays, level down to 0.1 J
        tank.adapt(0.0)
    assert tank.params.e_up == pytest.approx(0.1, abs=1e-12)
    assert tank.energy == tank.params.e_up
    assert tank.total == pytest.approx(1.5)  # moved, nothing created, nothing lost
    tank.adapt(10.0)  # contact again: the working tank takes the whole total, no more
    assert tank.energy == pytest.approx(1.5) and tank.reserve == pytest.approx(0.0)


def test_raising_the_level_never_creates_energy():
    tank = AdaptiveEnergyTank(OUTER, RULE, "filter")
    tank.reset()
    tank.energy, tank.reserve = 0.02, 0.03  # 0.05 J left of the budget
    tank.adapt(10.0)
    assert tank.params.e_up == 2.0
    assert tank.energy == pytest.approx(0.05) and tank.reserve == 0.0


def test_returned_energy_is_banked_while_the_budget_has_room():
    tank = AdaptiveEnergyTank(OUTER, RULE, "filter")
    tank.reset()
    tank.reserve = 1.0  # 0.9 J of the budget spent
    for _ in range(10):
        tank.tick(-50.0, -50.0, DT)  # the spring returns 50 mJ per tick; the tank is full
    assert tank.energy == 0.1 and tank.overflow == pytest.approx(0.5)
    tank.settle()
    assert tank.reserve == pytest.approx(1.5) and tank.overflow == 0.0
    for _ in range(20):
        tank.tick(-50.0, -50.0, DT)  # 1 J more: only 0.4 J fit in the 2 J budget
    tank.settle()
    assert tank.total == pytest.approx(2.0) and tank.total <= 2.0 + 1e-12


def test_fixed_tank_discards_overflow():
    tank = EnergyTank(TankParams(1.0, 0.0, -0.5), "filter")
    tank.tick(-10.0, -10.0, DT)
    assert tank.energy == 1.0 and tank.overflow == pytest.approx(0.01)
    tank.settle()
    assert tank.overflow == 0.0 and tank.total == 1.0 and tank.reserve == 0.0


def test_monitor_budget_fires_against_the_adapted_level():
    tank = AdaptiveEnergyTank(OUTER, RULE, "monitor")
    tank.reset()  # free space: 0.1 J for this decision, 1.9 J in reserve
    fired = [tank.tick(0.4, 0.4, DT) for _ in range(300)]
    assert any(t.flow_violation for t in fired)  # 0.4 W is over the 0.2 W free-space limit
    assert any(t.budget_violation for t in fired)  # the decision's 0.1 J run out
    assert tank.energy < 0.0  # monitor does not protect the tank


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 20.0),  # contact force of the decision [N]
            st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=60),
        ),
        min_size=1,
        max_size=30,
    ),
    st.floats(0.05, 3.0),
    st.floats(-2.0, -0.01),
    st.floats(0.0, 0.04),
)
def test_filter_guarantee_within_the_outer_budget(decisions, budget, edot_out, e_low):
    """Per tick: tank in [E_low, level], applied flow within the adapted limit. Per decision:
    spring work at most level - E_low. Over the sequence: at most B - E_low, total <= B."""
    outer = TankParams(budget, e_low, edot_out)
    rule = AdaptiveTankParams.for_outer(outer, level_free=min(e_low + 0.01, budget))
    tank = AdaptiveEnergyTank(outer, rule, "filter")
    tank.reset(0.0)
    work = 0.0
    for force, powers in decisions:
        tank.adapt(force)
        p = tank.params
        assert rule.level_free <= p.e_up <= budget and edot_out <= p.edot_low <= rule.edot_free
        assert tank.total <= budget + 1e-12 and tank.reserve >= 0.0
        decision_work = 0.0
        for p_cmd, p_hold in powers:
            t = tank.tick(p_cmd, p_hold, DT)
            applied = p_hold if t.hold else p_cmd
            decision_work += t.alpha * applied * DT
            assert e_low <= tank.energy <= p.e_up
            assert -t.flow <= -p.edot_low + 1e-9
            assert not t.budget_violation and not t.flow_violation
        tank.settle()
        assert decision_work <= p.e_up - e_low + 1e-9
        work += decision_work
        assert tank.total <= budget + 1e-12
    assert work <= budget - e_low + 1e-9


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"level_free": 0.0, "edot_free": -0.2}, "level_free=0.0"),
        ({"level_free": math.nan, "edot_free": -0.2}, "level_free=nan"),
        ({"level_free": 0.1, "edot_free": 0.0}, "edot_free=0.0"),
        ({"level_free": 0.1, "edot_free": -0.2, "force_contact": 1.0}, "force_contact=1.0"),
        ({"level_free": 0.1, "edot_free": -0.2, "force_free": -1.0}, "force_free=-1.0"),
        ({"level_free": 0.1, "edot_free": -0.2, "memory": 1.0}, "memory=1.0"),
        ({"level_free": True, "edot_free": -0.2}, "level_free=True"),
    ],
)
def test_bad_rule_names_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveTankParams(**kwargs)


@pytest.mark.parametrize(
    "outer, kwargs, match",
    [
        (TankParams(2.0, 0.0, -0.5), {"level_free": 3.0}, r"level_free=3.0 J .* e_up=2.0"),
        (TankParams(2.0, 0.5, -0.5), {"level_free": 0.4}, r"level_free=0.4 J .* e_low=0.5"),
        (TankParams(2.0, 0.0, -0.5), {"edot_free": -0.7}, r"edot_free=-0.7 W .* edot_low=-0.5"),
        (TankParams(2.0, 0.0, -math.inf), {}, "edot_low=-inf W"),
        (TankParams(2.0, 0.0, -0.5), {"level": 0.1}, r"unknown adaptive keys \['level'\]"),
    ],
)
def test_rule_outside_the_outer_tank_is_refused(outer, kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveTankParams.for_outer(outer, **kwargs)


def test_defaults_for_an_outer_tank():
    rule = AdaptiveTankParams.for_outer(TankParams(8.0, 0.0, -0.7))
    assert rule.level_free == 0.2 and rule.edot_free == pytest.approx(-0.35)
    assert AdaptiveTankParams.for_outer(TankParams(0.01, 0.0, -0.5)).level_free == 0.01
    with pytest.raises(ValueError, match=r"level_free=3\.0"):
        AdaptiveEnergyTank(TankParams(1.0), AdaptiveTankParams(3.0, -0.2))

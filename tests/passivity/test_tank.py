"""Unit tests of the energy tank in each mode (pure NumPy, no physics)."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from passivity import EnergyTank, TankMode, TankParams

DT = 1e-3


def test_off_and_monitor_change_nothing_and_report():
    for mode in ("off", "monitor"):
        tank = EnergyTank(TankParams(1.0, 0.0, -0.5), mode)
        t = tank.tick(p_cmd=2.0, p_hold=2.0, dt=DT)  # drains 2 W: over the 0.5 W limit
        assert t.alpha == 1.0 and not t.hold
        assert t.flow_violation and not t.budget_violation
        assert tank.energy == pytest.approx(1.0 - 2.0 * DT)


def test_monitor_budget_fires_and_tank_goes_below_bound():
    tank = EnergyTank(TankParams(0.01, 0.0, -math.inf), "monitor")
    fired = [tank.tick(5.0, 5.0, DT).budget_violation for _ in range(3)]
    assert fired == [False, True, True]  # 0.01 - 0.005 > 0, then 0.005 - 0.005 <= 0
    assert tank.energy < 0.0  # monitor does not protect the tank


def test_energy_above_bound_is_not_stored():
    tank = EnergyTank(TankParams(1.0, 0.0, -0.5), "monitor")
    tank.tick(-10.0, -10.0, DT)  # the spring absorbs energy
    assert tank.energy == 1.0


def test_filter_flow_scaling_hits_the_limit_exactly():
    tank = EnergyTank(TankParams(5.0, 0.0, -0.5), TankMode.FILTER)
    t = tank.tick(2.0, 2.0, DT)
    assert t.alpha == pytest.approx(0.25)
    assert t.flow == pytest.approx(-0.5)
    assert not t.flow_violation and t.intervened


def test_filter_no_scaling_within_limit():
    tank = EnergyTank(TankParams(5.0, 0.0, -0.5), "filter")
    t = tank.tick(0.3, 0.3, DT)
    assert t.alpha == 1.0 and not t.intervened


def test_filter_stiffness_hold_on_empty_tank_and_decrease_applied():
    tank = EnergyTank(TankParams(1.0, 0.0, -math.inf), "filter")
    tank.energy = 0.001
    # New stiffness would drain 5 W (empties the tank), the previous one only 0.1 W: hold.
    t = tank.tick(5.0, 0.1, DT)
    assert t.hold and t.alpha == 1.0
    assert tank.energy == pytest.approx(0.001 - 0.1 * DT)
    # A command that drains less than the previous one is always applied.
    t = tank.tick(0.05, 3.0, DT)
    assert not t.hold


def test_filter_empty_tank_lands_on_lower_bound():
    tank = EnergyTank(TankParams(1.0, 0.2, -math.inf), "filter")
    tank.energy = 0.2005
    t = tank.tick(1.0, 1.0, DT)  # would take 1 mJ, only 0.5 mJ left
    assert t.alpha == pytest.approx(0.5)
    assert tank.energy == pytest.approx(0.2)
    t = tank.tick(1.0, 1.0, DT)  # empty: the spring may not do any positive work
    assert t.alpha == 0.0 and tank.energy == pytest.approx(0.2)
    assert not t.budget_violation


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=400),
    st.floats(0.05, 10.0),
    st.floats(-2.0, 0.0),
)
def test_filter_guarantee_on_arbitrary_power_sequences(powers, e_up, edot_low):
    """Tank within bounds, applied flow within the limit, spring work bounded by E_T(0)."""
    tank = EnergyTank(TankParams(e_up, 0.0, edot_low), "filter")
    work = 0.0
    for p_cmd, p_hold in powers:
        t = tank.tick(p_cmd, p_hold, DT)
        applied = p_hold if t.hold else p_cmd
        work += t.alpha * applied * DT
        assert 0.0 <= tank.energy <= e_up
        assert -t.flow <= -edot_low + 1e-9
        assert not t.budget_violation and not t.flow_violation
    assert work <= e_up + 1e-9


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"e_up": -1.0}, "e_up"),
        ({"e_up": 0.0}, "e_up"),
        ({"e_up": float("nan")}, "e_up"),
        ({"e_low": 7.0}, "e_low"),
        ({"edot_low": 0.5}, "edot_low"),
    ],
)
def test_bad_parameters_name_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TankParams(**kwargs)


def test_bad_mode():
    with pytest.raises(ValueError, match="tank_mode='drain'"):
        EnergyTank(TankParams(), "drain")

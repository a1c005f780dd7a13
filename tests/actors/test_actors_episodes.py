"""The episode records of the rollout and evaluation actors (no env: hand-made step infos)."""

from __future__ import annotations

import pytest

from actors.episodes import (
    EPISODE_FIELDS,
    EPISODE_RECORD_FIELDS,
    EpisodeTally,
    episode_record,
    evaluation_record,
)


def _info(tank_energy, *, force=False, tank=False, flow=False, success=False, cost=0.0, peak=0.0):
    return {
        "force_max": peak,
        "violations": {"force": force, "tank": tank, "flow": flow},
        "tank_energy": tank_energy,
        "success": success,
        "cost": cost,
    }


def _tally():
    tally = EpisodeTally()
    tally.add(1.5, _info(5.0, flow=True, peak=12.0), recovery=True)
    tally.add(-0.5, _info(4.0, peak=31.5))
    last = _info(3.5, tank=True, cost=1.0)
    tally.add(2.0, last, recovery=True)
    return tally, last


def test_tally_counts_steps_return_recovery_and_any_violation():
    tally, _ = _tally()
    assert (tally.steps, tally.ret, tally.recovery) == (3, 3.0, 2)
    # Measured at least once, even when a later step no longer violates it.
    assert tally.violated == {"force": False, "tank": True, "flow": True}
    assert tally.peak_force == 31.5  # the largest of the steps' peaks, not the last one


def test_episode_record():
    tally, last = _tally()
    rec = episode_record(tally, last, 6.0, terminated=True, truncated=False)
    assert list(rec) == list(EPISODE_FIELDS)
    assert rec == {
        "success": False,
        "terminated": True,
        "truncated": False,
        "violation": True,
        "violation_force": False,
        "violation_tank": True,
        "violation_flow": True,
        "energy_used": 2.5,
        "tank_energy": 3.5,
        "steps": 3,
        "recovery_rate": pytest.approx(2 / 3),
        "return": 3.0,
    }


def test_evaluation_record_shares_the_outcome_fields():
    tally, last = _tally()
    trace = [6.0, 5.0, 4.0, 3.5]
    rec = evaluation_record(7, tally, last, 6.0, 0.25, trace)
    assert list(rec) == list(EPISODE_RECORD_FIELDS)
    assert rec["seed"] == 7 and rec["duration_s"] == 0.25 and rec["tank_energy"] == trace
    assert rec["peak_force_n"] == 31.5
    full = episode_record(tally, last, 6.0, terminated=True, truncated=False)
    shared = set(EPISODE_RECORD_FIELDS) & set(EPISODE_FIELDS) - {"tank_energy"}
    assert {k: rec[k] for k in shared} == {k: full[k] for k in shared}

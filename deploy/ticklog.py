"""What the control loop (``deploy.controller``) counts and times, tick by tick.

:class:`TickLog` holds the loop's counters (ticks, deadlines, actions, holds, episodes,
violations) and its raw timing samples; the loop updates them in place, and the summary reads
them (:meth:`TickLog.counters`, :meth:`TickLog.timing_stats`).

Counters (in the summary): ``ticks``, ``ticks_per_s``, ``missed_deadlines`` (ticks that
finished after their 1 ms deadline) and ``missed_share``, ``late_over_1ms``, ``max_lag_ms``,
``slips`` (more than 20 ms behind: clock re-anchored), ``tick_work_us``,
``observations_published``, ``payloads_received``, ``actions_applied``, ``recoveries``
(applied actions of the recovery policy), ``action_age_ms``, ``policy_versions``,
``hold_ticks``, ``holds_entered``, ``hold_ticks_trailing`` (the current hold streak),
``last_applied_tick``, ``dropped`` (by reason: the protocol's, among them
``unauthenticated``, ``wrong_key``, ``bad_mac``, and the gate's, among them ``replay``),
``dropped_total``, ``drain_limit_ticks`` (ticks that met the controller's
``DRAIN_PER_TICK``), ``episodes``, ``successes``, ``episode_end`` (by cause),
``violation_ticks`` (force/tank/flow), ``filter_interventions``.

Timing (``timing`` in the final summary; ``--timing PATH`` also writes the raw arrays as an
.npz): ``tick_period_ns`` (time between the starts of two consecutive ticks; the pair
around an episode reset is left out, it re-anchors the clock), ``wake_late_us`` (a tick's
start after its release: the sleep's overshoot), ``tick_work_us`` (a tick's start to its
end), ``action_tick``, ``obs_to_action_ns`` (observation published -> its action applied, on
the controller's clock, so quantised to the tick: this is what the robot sees),
``inference_ns`` (the server's ``t_send - t_recv``) and ``obs_to_server_ns`` (the server's
``t_recv`` minus ``t_obs``: the observation's way to the server, meaningful only where both
processes read the same clock, i.e. run on one machine) per applied action, and
``action_age_us`` (age of the action in force, every tick that does not hold). The summary
reports p50/p99/max of the period, of its error ``|period - 1 ms|``, of observation-to-action
and of the action age. At most ``TIMING_CAP`` ticks are kept (about 33 min); later ticks are
counted, not stored.
"""

from __future__ import annotations

from array import array
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

#: The control tick: one per millisecond.
TICK_NS = 1_000_000
#: Raw per-tick timing samples kept (8 + 4 bytes a tick).
TIMING_CAP = 2_000_000
#: The largest value an ``int32`` sample holds; longer times are stored as this.
I32_MAX = (1 << 31) - 1


class TickLog:
    """The control loop's counters and raw timing samples (see the module docstring)."""

    def __init__(self) -> None:
        self.c: Counter[str] = Counter()
        self.violations: Counter[str] = Counter()
        self.episode_end: Counter[str] = Counter()
        self.versions: set[int] = set()
        self.age_sum_ms = 0.0
        self.age_max_ms = 0.0
        self.max_lag_ms = 0.0
        self.last_applied_tick = -1
        self.hold_trailing = 0
        self.work_ns_sum = 0
        self.work_ns_max = 0
        self.periods = array("q")
        self.wake_late_us = array("i")  # tick start after its release (sleep overshoot)
        self.work_us = array("i")  # tick start to tick end
        self.ages_us = array("i")
        self.action_tick = array("q")
        self.obs_to_action = array("q")
        self.inference = array("q")
        self.obs_to_server = array("q")

    def action_applied(self, action: Any, now: int, tick: int) -> None:
        """Count an action the loop applied at `now` in `tick` (a ``protocol.Action``; once
        per policy period, not every tick): its age, policy version and timing samples."""
        c = self.c
        c["actions_applied"] += 1
        c["recoveries"] += action.recovery
        self.versions.add(action.policy_version)
        age_ns = now - action.t_obs_ns
        age = age_ns / 1e6
        self.age_sum_ms += age
        self.age_max_ms = max(self.age_max_ms, age)
        self.last_applied_tick = tick
        if len(self.action_tick) < TIMING_CAP:
            self.action_tick.append(tick)
            self.obs_to_action.append(age_ns)
            self.inference.append(action.t_send_ns - action.t_recv_ns)
            self.obs_to_server.append(action.t_recv_ns - action.t_obs_ns)

    def missed_deadline(self, lag_ns: int) -> None:
        """Count a tick that ended `lag_ns` after its deadline (only such ticks call it)."""
        self.c["missed_deadlines"] += 1
        self.max_lag_ms = max(self.max_lag_ms, lag_ns / 1e6)
        if lag_ns > TICK_NS:
            self.c["late_over_1ms"] += 1

    def counters(self, loop_s: float, dropped: Mapping[str, int]) -> dict[str, Any]:
        """The summary's counters, from ``ticks`` to ``filter_interventions``; ``loop_s`` is
        the loop's time so far, ``dropped`` the gate's drops by reason."""
        c = self.c
        ticks = c["ticks"]
        applied = c["actions_applied"]
        dropped = dict(dropped)
        return {
            "ticks": ticks,
            "ticks_per_s": ticks / loop_s if loop_s > 0 else None,
            "missed_deadlines": c["missed_deadlines"],
            "missed_share": c["missed_deadlines"] / ticks if ticks else None,
            "late_over_1ms": c["late_over_1ms"],
            "max_lag_ms": self.max_lag_ms,
            "tick_work_us": {
                "mean": self.work_ns_sum / 1e3 / ticks if ticks else None,
                "max": self.work_ns_max / 1e3 if ticks else None,
            },
            "slips": c["slips"],
            "observations_published": c["observations_published"],
            "payloads_received": c["payloads_received"],
            "actions_applied": applied,
            "recoveries": c["recoveries"],
            "action_age_ms": {
                "mean": self.age_sum_ms / applied if applied else None,
                "max": self.age_max_ms if applied else None,
            },
            "policy_versions": sorted(self.versions),
            "hold_ticks": c["hold_ticks"],
            "holds_entered": c["holds_entered"],
            "hold_ticks_trailing": self.hold_trailing,
            "last_applied_tick": self.last_applied_tick,
            "dropped": dropped,
            "dropped_total": sum(dropped.values()),
            "drain_limit_ticks": c["drain_limit_ticks"],
            "episodes": c["episodes"],
            "successes": c["successes"],
            "episode_end": dict(self.episode_end),
            "violation_ticks": dict(self.violations),
            "filter_interventions": c["filter_interventions"],
        }

    def timing_arrays(self) -> dict[str, np.ndarray]:
        """The raw timing samples (see the module docstring)."""
        return {
            "tick_period_ns": np.frombuffer(self.periods, np.int64).copy(),
            "wake_late_us": np.frombuffer(self.wake_late_us, np.int32).copy(),
            "tick_work_us": np.frombuffer(self.work_us, np.int32).copy(),
            "action_age_us": np.frombuffer(self.ages_us, np.int32).copy(),
            "action_tick": np.frombuffer(self.action_tick, np.int64).copy(),
            "obs_to_action_ns": np.frombuffer(self.obs_to_action, np.int64).copy(),
            "inference_ns": np.frombuffer(self.inference, np.int64).copy(),
            "obs_to_server_ns": np.frombuffer(self.obs_to_server, np.int64).copy(),
        }

    def timing_stats(self) -> dict[str, Any]:
        """p50/p99/max (ms) of the raw timing samples."""
        a = self.timing_arrays()
        period = a["tick_period_ns"] / 1e6
        return {
            "tick_period_ms": percentiles(period),
            "period_error_ms": percentiles(np.abs(period - TICK_NS / 1e6)),
            "obs_to_action_ms": percentiles(a["obs_to_action_ns"] / 1e6),
            "action_age_ms": percentiles(a["action_age_us"] / 1e3),
            "inference_ms": percentiles(a["inference_ns"] / 1e6),
            "truncated": len(self.periods) >= TIMING_CAP,
        }

    def write_timing(self, path: str | Path) -> None:
        """The raw timing samples as an .npz at ``path`` (its folder is made if missing)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **self.timing_arrays())


def percentiles(x: np.ndarray) -> dict[str, Any]:
    """``n``, ``p50``, ``p99``, ``max`` of a sample (None for an empty one)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(x, [50, 99])
    return {"n": int(x.size), "p50": float(p50), "p99": float(p99), "max": float(x.max())}

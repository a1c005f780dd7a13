"""The 1 kHz control process (``passive-rl control``).

A task env (``--task``: the maze's :class:`maze.env.PassiveMazeEnv` by default, or the peg's;
config ``eb6-ef5``: ``E_up`` 6 J, ``Edot_low`` -0.5 W) stands in for the robot, in real time:
one ``env.run_ticks(1)`` per 1 ms deadline (``time.sleep`` to it, never a busy wait). ``--layer
on`` runs the tank as the passivity layer (``filter``), ``--layer off`` only monitors it
(``monitor``): the same impedance law, tank rules and constraint checks as training.

Per policy period (``--policy-rate``, default 10 Hz = 100 ticks) the controller publishes the
observation, signed with the deployment key (``--key FILE``, see ``deploy.protocol``); it never
waits on the network: every tick it takes at most ``DRAIN_PER_TICK`` payloads from the action
subscriber's bounded ring (``RingChannel(ACTION_RING)``, ``try_recv``), checks each one's size
before copying it, verifies its MAC and keeps the newest valid action. Whatever is left waits
for the next tick, so a flood costs a tick at most ``DRAIN_PER_TICK`` checks. The ring is
larger than what Zenoh's per-peer rate limit lets all peers together put into it between two
ticks (``deploy.transport``), so junk cannot push an authenticated action out of it before the
loop has seen it; and every dropped payload is seen and counted.

Scheduling (``--realtime``, default ``auto``; ``deploy.realtime``): where the process may, the
loop thread runs under SCHED_FIFO, the process's memory is locked and the loop thread is
pinned to one CPU (``--cpu``, default the last one the process may use), so that neither
other threads (Zenoh's receive threads in a flood among them), nor paging, nor migration can
delay its ticks. The summary says what was obtained (``realtime``, ``memory_lock``,
``cpu_affinity``), and a line on stderr at start says when any of them was not. The garbage
collector does not run on its own during the loop: the heap is frozen when the loop starts,
and a collection that falls due runs in the slack before a deadline, never inside a tick.

Action semantics (those of ``PassiveMazeEnv.step``): when a fresh action arrives, the setpoint
becomes the *measured* tool tip plus ``(dp_x, dp_y, 0)`` (z on the maze plane, orientation
held), the motion frame follows the displacement, and the commanded stiffness is ``(k1, k2)``
(in filter mode the tank may hold the previous one). The action stays commanded until the next
one.

Hold: while the newest applied action is older than ``--max-action-age-ms`` (age measured on
the controller's clock from the observation it answers), or before any action came, the
controller holds: the setpoint is not moved, the commanded stiffness becomes the currently
applied one (so it cannot rise), and the tank rules run unchanged. A fresh action ends the hold.

Live counters: a queryable on ``PREFIX/control/info`` answers the summary below as JSON (in
the slack before a deadline only; read-only and not authenticated: anyone who can reach the
process can read its counters). ``--listen ENDPOINT`` gives the process an endpoint of its own,
so that a monitor can query it without going through the server.

Summary (printed as one JSON line at the end, ``--summary PATH`` also writes it): the loop's
counters (``deploy.ticklog``: ticks and missed deadlines, observations, actions and their age,
holds, drops by reason, episodes, violations), ``auth`` (``hmac-sha256`` with the key id, or
``none``), ``stream``, ``realtime``, ``memory_lock``, ``cpu_affinity``, ``error``, ``tank``
(``energy``: the energy left of the budget, ``e_up`` and ``edot_low``: the config's tank, for a
self-adaptive one (``ad<B>``, ``ad<B>-ef<F>``, docs/design/ADAPTIVE_TANK.md) its outer budget
and flow bound; a self-adaptive tank adds the adapted ``level`` and ``flow_limit`` in force,
the ``working`` tank and the ``reserve``, the ``contact`` measure, and the range of the level
and flow limit over the run's ``decisions``); in the final summary also ``timing``
(percentiles, below).

Timing (``timing`` in the final summary; ``--timing PATH`` also writes the raw arrays as an
.npz; ``deploy.ticklog`` lists them): the p50/p99/max of the tick period, of its error
``|period - 1 ms|``, of observation-to-action (observation published -> its action applied, on
the controller's clock: what the robot sees) and of the age of the action in force. At most
``TIMING_CAP`` ticks are kept (about 33 min); later ticks are counted, not stored.

The summary is written even when the run fails (``exit`` is then ``error`` and ``error`` says
why); ``--summary`` and ``--timing`` are checked to be writable before the run starts.

Episodes end as in the env: on reaching the goal (checked at the policy rate), on an enforced
violation (``eb6-ef5`` enforces force, budget and flow; with the layer on only force can fire),
or at the time limit (``--max-episode-s``); then the env is reset and the deadline clock
re-anchored (a reset is not a missed deadline), and actions for the old episode are dropped.

Here: :class:`ControlSettings` (the options), :class:`Controller` (the real-time loop and its
I/O) and :func:`control` (the command). Elsewhere, and still importable from here: the robot
and its tank loop (``deploy.core.ControlCore``), the action gate (``deploy.gate``), the
counters and timing samples (``deploy.ticklog``) and the real-time helpers
(``deploy.realtime``).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from deploy import protocol
from deploy.core import ControlCore
from deploy.gate import ActionGate
from deploy.realtime import (
    REALTIME_MODES,
    RealtimeMode,
    collect_if_due,
    locked_memory,
    paused_gc,
    pinned_cpu,
    realtime_scheduling,
    tight_timer_slack,
)
from deploy.realtime import RT_CPU_LIMIT_S as RT_CPU_LIMIT_S  # re-exported (was defined here)
from deploy.realtime import RT_PRIORITY as RT_PRIORITY  # re-exported (was defined here)
from deploy.ticklog import I32_MAX, TICK_NS, TIMING_CAP, TickLog
from deploy.ticklog import percentiles as percentiles  # re-exported (was defined here)
from deploy.transport import PeerSettings
from rerun_sink import parse_sink

if TYPE_CHECKING:  # the recorder (Rerun) is imported where it is built
    from deploy.recording import EnergyRecorder

#: Behind the schedule by more than this, the deadline clock is re-anchored (a "slip").
MAX_LAG_NS = 20 * TICK_NS
#: The recorder, an info reply or the garbage collector may use the slack before a deadline
#: only when this much is left.
PUMP_SLACK_NS = 400_000
#: Longest a live-counters query waits for slack before the loop answers it anyway.
INFO_MAX_WAIT_NS = 200_000_000
#: Capacity of the action subscriber's ring; Zenoh keeps the newest when it is full.
ACTION_RING = 64
#: Payloads checked per tick at most: bounds the time a flood can take from one tick.
DRAIN_PER_TICK = 24


@dataclass
class ControlSettings(PeerSettings):
    """The options of ``passive-rl control`` (each field's docstring is its ``--help`` line),
    with those it shares with the policy server (`deploy.transport.PeerSettings`: ``prefix``,
    ``key``, ``insecure_no_auth``, ``allow_remote``, keyword-only)."""

    layer: bool = field(default=True, metadata={"values": {"on": True, "off": False}})
    """passivity layer: on = tank filter, off = tank monitor only"""
    policy_rate: float = 10.0
    """observation/action rate in Hz"""
    duration: float | None = None
    """stop after this many seconds of wall time"""
    episodes: int | None = None
    """stop after N episodes"""
    max_action_age_ms: float | None = None
    """an applied action older than this (from its observation) makes the controller hold
    (default: 2.5 policy periods, 250 ms at 10 Hz)"""
    max_episode_s: float = 20.0
    """episode time limit in seconds"""
    config: str = "eb6-ef5"
    """experiment config of the tank: agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive ad<B>,
    ad<B>-ef<F>"""
    task: Literal["maze", "peg-in-hole"] = "maze"
    """the simulated robot's task (maze or peg-in-hole); serve a policy trained on it"""
    seed: int = 0
    """seed of the first episode's reset"""
    endpoint: str = protocol.DEFAULT_ENDPOINT
    """Zenoh endpoint of the server to connect to"""
    listen: str | None = field(default=None, metadata={"metavar": "ENDPOINT"})
    """also listen on this endpoint (e.g. for control/info queries that do not go through the
    server)"""
    rerun: str | None = field(default=None, metadata={"metavar": "SINK"})
    """record energy traces with Rerun: save:PATH (.rrd file), spawn[:PORT] (start a viewer),
    serve[:PORT] (gRPC server on 127.0.0.1 only; view with rerun
    rerun+http://127.0.0.1:PORT/proxy)"""
    summary: str | None = field(default=None, metadata={"metavar": "PATH"})
    """also write the final counters as JSON to PATH"""
    timing: str | None = field(default=None, metadata={"metavar": "PATH"})
    """write the raw tick periods and action latencies as .npz to PATH"""
    realtime: RealtimeMode = "auto"
    """run the 1 kHz loop thread under SCHED_FIFO so that other threads and processes (a flood's
    receive work included) cannot delay it: auto = when permitted (default), on = fail if not,
    off = never"""
    cpu: int | None = field(default=None, metadata={"metavar": "N"})
    """pin the loop thread to CPU N (default: the last CPU this process may use; not pinned
    with --realtime off)"""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.policy_rate) and 0.1 <= self.policy_rate <= 1000):
            raise ValueError(f"--policy-rate={self.policy_rate} Hz must be in [0.1, 1000]")
        if self.duration is not None and not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"--duration={self.duration} s must be > 0")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes={self.episodes} must be >= 1")
        if self.max_action_age_ms is None:
            self.max_action_age_ms = 2500.0 / self.policy_rate
        if not (np.isfinite(self.max_action_age_ms) and self.max_action_age_ms > 0):
            raise ValueError(f"--max-action-age-ms={self.max_action_age_ms} must be > 0")
        if not (np.isfinite(self.max_episode_s) and self.max_episode_s > 0):
            raise ValueError(f"--max-episode-s={self.max_episode_s} must be > 0")
        if self.realtime not in REALTIME_MODES:
            raise ValueError(
                f"--realtime={self.realtime!r} must be {', '.join(REALTIME_MODES[:-1])} or "
                f"{REALTIME_MODES[-1]}"
            )
        if self.cpu is not None and (isinstance(self.cpu, bool) or int(self.cpu) != self.cpu):
            raise ValueError(f"--cpu={self.cpu!r} must be a CPU number")
        if self.cpu is not None and self.realtime == "off":
            raise ValueError(f"--cpu={self.cpu} pins the real-time loop; not with --realtime off")
        if self.cpu is not None and hasattr(os, "sched_getaffinity"):
            allowed = sorted(os.sched_getaffinity(0))
            if self.cpu not in allowed:
                raise ValueError(
                    f"--cpu={self.cpu} is not one of the CPUs this process may use: {allowed}"
                )

    @property
    def ticks_per_policy(self) -> int:
        return max(1, round(1000.0 / self.policy_rate))


class Controller:
    """Real-time loop around :class:`ControlCore`, Zenoh I/O and the optional recorder."""

    def __init__(self, settings: ControlSettings, stop: threading.Event | None = None) -> None:
        self.s = settings
        self.keys = protocol.keys(settings.prefix)
        self.auth = settings.message_auth()  # before anything starts: a bad key file fails here
        # A fresh random id per run: actions must echo it, so none recorded from an earlier run
        # (same seq numbers, same key) can be played back into this one.
        self.stream = secrets.randbits(64) | 1
        self.rerun_sink = parse_sink(settings.rerun)
        self.stop = stop or threading.Event()
        self.log = TickLog()  # the loop's counters and raw timing samples
        self.exit_reason = "stopped"
        self.loop_s = 0.0
        self.wall_s: float | None = None
        self.t_start_ns = 0
        self.error: str | None = None
        self.realtime: str | None = None
        self.memory_lock: str | None = None  # locked_memory's outcome
        self.cpu_affinity: str | None = None  # pinned_cpu's outcome
        self.core: ControlCore | None = None
        self.gate = ActionGate(
            int(settings.max_action_age_ms * 1e6), auth=self.auth, stream=self.stream
        )

    def run(self) -> dict[str, Any]:
        """Run until ``--duration``, ``--episodes``, ``stop`` or SIGINT/SIGTERM; the summary."""
        from deploy.transport import stop_on_signals

        with stop_on_signals(self.stop):
            return self._run()

    def _run(self) -> dict[str, Any]:
        """The run's steps: the core and the recorder, the session and its endpoints, the
        loop's guards, the loop; then (session closed, guards undone) the summary."""
        import zenoh

        from deploy.transport import publisher_qos

        s = self.s
        core = ControlCore(s.config, s.layer, s.seed, s.ticks_per_policy, task=s.task)
        self.core = core
        recorder = self._recorder(core)
        t_wall0 = time.monotonic()
        with self._open_session() as session, contextlib.ExitStack() as loop_scope:
            pub = session.declare_publisher(self.keys["obs"], **publisher_qos())
            sub = session.declare_subscriber(
                self.keys["action"], zenoh.handlers.RingChannel(ACTION_RING)
            )
            info_q = session.declare_queryable(
                self.keys["control_info"], zenoh.handlers.RingChannel(4)
            )
            if recorder is not None:
                recorder.marker(0, "episode 0 start", episode=0)
            self._guard_loop(loop_scope)
            self._loop(core, recorder, pub, sub, info_q)
        self.wall_s = time.monotonic() - t_wall0
        if recorder is not None:
            recorder.close()
        return self.summary(recorder)

    def _recorder(self, core: ControlCore) -> EnergyRecorder | None:
        """The energy recorder of ``--rerun`` (None without one)."""
        from deploy.recording import EnergyRecorder

        if self.rerun_sink is None:
            return None
        cfg = core.env.config
        return EnergyRecorder(
            self.rerun_sink,
            flow_limit=cfg.tank.edot_low,
            force_limit=cfg.force_limit,
            e_up=cfg.tank.e_up,
            e_low=cfg.tank.e_low,
            adaptive=core.adaptive,
            scene=core.env.model,
            maze=core.task.name == "maze",
        )

    def _open_session(self) -> Any:
        """The run's Zenoh session, to be entered: it connects to ``endpoint`` and listens on
        ``listen`` (checked to be free first); ValueError when Zenoh cannot open it."""
        import zenoh

        from deploy.transport import check_port_free, session_config

        s = self.s
        listen = [s.listen] if s.listen else []
        for endpoint in listen:
            check_port_free(endpoint)
        conf = session_config(
            connect=[s.endpoint], listen=listen, prefix=s.prefix, allow_remote=s.allow_remote
        )
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            raise ValueError(
                f"cannot open the Zenoh session (connect {s.endpoint}, listen "
                f"{listen}): {str(e).splitlines()[0][:200]}"
            ) from None

    def _guard_loop(self, scope: contextlib.ExitStack) -> None:
        """Enter the loop's guards into ``scope`` (``deploy.realtime``, as ``--realtime``
        allows): tight timer slack, locked memory, the pinned CPU, SCHED_FIFO (a note on
        stderr when one of the last three is not obtained), and last the paused collector."""
        s = self.s
        tight_timer_slack()
        # Memory first: mlockall faults every page in, which takes long enough to trip the
        # real-time CPU limit (RLIMIT_RTTIME, SIGXCPU) if it ran under SCHED_FIFO.
        self.memory_lock = scope.enter_context(locked_memory(s.realtime))
        self.cpu_affinity = scope.enter_context(pinned_cpu(s.realtime, s.cpu))
        self.realtime = scope.enter_context(realtime_scheduling(s.realtime))
        if (
            not self.realtime.startswith("SCHED_FIFO")
            or not self.memory_lock.startswith("locked")
            or not self.cpu_affinity.startswith("cpu")
        ):
            # Said at start, not only in the summary: the loop's timing is not guarded.
            print(
                f"passive-rl control: note: loop scheduling {self.realtime}, memory "
                f"{self.memory_lock}, CPU {self.cpu_affinity}; deadlines may be missed "
                "under load",
                file=sys.stderr,
                flush=True,
            )
        scope.enter_context(paused_gc())

    def _loop(
        self,
        core: ControlCore,
        recorder: EnergyRecorder | None,
        pub: Any,
        sub: Any,
        info_q: Any,
    ) -> None:
        """The 1 kHz loop, until ``--duration``, ``--episodes`` or ``stop``. Per tick: 1. the
        newest valid action, 2. hold on a stale or missing one, 3. the observation at the
        policy rate, 4. one control tick, 5. at an episode's end the reset, 6. deadline
        bookkeeping, the slack's work (info reply, recorder, collector) and the sleep.

        One function, longer than the rest, on purpose: a tick's work runs on locals only. A
        call per step, with the loop's state carried in and out of it, would add calls,
        attribute lookups and tuples to every tick, so what runs every tick stays inline (the
        drain, the hold rule, the control tick and its violation checks, the recorder's
        stores, the deadline arithmetic and the sleep). What does not run every tick is a
        method of its own: an applied action's bookkeeping (`TickLog.action_applied`, once per
        policy period), the observation (:meth:`_publish_observation`, once per policy
        period), a missed deadline (`TickLog.missed_deadline`), a live-counters reply
        (:meth:`_answer_info`) and the episode's end (:meth:`_episode_end`)."""
        from maze.config import VIOLATION_TYPES

        s = self.s
        tpp = s.ticks_per_policy
        env = core.env
        max_ep_ticks = max(1, round(s.max_episode_s * 1000))
        enforced = env.config.enforce
        gate = self.gate
        max_payload = protocol.MAX_PAYLOAD
        tank = env.tank
        adaptive = core.adaptive
        log = self.log
        c = log.c
        seq = 0
        tick = 0
        last_info_ns = time.monotonic_ns()
        current: protocol.Action | None = None
        holding = True
        periods, ages_us = log.periods, log.ages_us
        wake_late, work_us = log.wake_late_us, log.work_us
        prev_start = None  # start of the previous tick (None after a reset)
        t_start = self.t_start_ns = time.monotonic_ns()
        t_end = None if s.duration is None else t_start + int(s.duration * 1e9)
        release = t_start  # when the current tick may start; it must end by + TICK_NS
        while not self.stop.is_set():
            now = time.monotonic_ns()
            if t_end is not None and now >= t_end:
                self.exit_reason = "duration"
                break
            if prev_start is not None and len(periods) < TIMING_CAP:
                periods.append(now - prev_start)
                wake_late.append(min(max(now - release, 0) // 1000, I32_MAX))
            prev_start = now
            # 1. Newest valid action, without waiting; at most DRAIN_PER_TICK checks.
            newest = None
            for _ in range(DRAIN_PER_TICK):
                sample = sub.try_recv()
                if sample is None:
                    break
                c["payloads_received"] += 1
                zbytes = sample.payload
                if len(zbytes) > max_payload:  # by its size, before copying it
                    gate.oversized(len(zbytes))
                    continue
                act = gate.offer(zbytes.to_bytes(), now)
                if act is not None:
                    newest = act
            else:
                c["drain_limit_ticks"] += 1
            if newest is not None:
                core.apply(newest.action)
                current = newest
                holding = False
                log.action_applied(newest, now, tick)
            # 2. Hold on a stale or missing action.
            if current is None or now - current.t_obs_ns > gate.max_age_ns:
                if not holding:
                    core.hold()
                    holding = True
                    c["holds_entered"] += 1
                c["hold_ticks"] += 1
                log.hold_trailing += 1
            else:
                log.hold_trailing = 0
                if len(ages_us) < TIMING_CAP:  # age of the action in force
                    ages_us.append(min((now - current.t_obs_ns) // 1000, I32_MAX))
            # 3. Observation at the policy rate (and the goal check).
            end = None
            if core.episode_ticks % tpp == 0:
                if core.episode_ticks and core.in_goal():
                    end = "success"
                else:
                    seq += 1
                    self._publish_observation(core, pub, seq)
            # 4. One control tick.
            if end is None:
                stats = core.tick()
                tick += 1
                c["ticks"] += 1
                c["filter_interventions"] += stats.interventions
                for k in VIOLATION_TYPES:
                    if getattr(stats, k):
                        log.violations[k] += 1
                        if k in enforced:
                            end = "violation"
                if end is None and core.episode_ticks >= max_ep_ticks:
                    end = "time_limit"
                if recorder is not None:
                    # One-tick stats: flow_min, alpha_min are this tick's flow and alpha
                    # (valid for the native kernel too, which does not fill tank.last).
                    g = env.gains.k_action
                    values = (
                        tick,
                        tank.energy,
                        stats.flow_min,
                        stats.alpha_min,
                        g[0],
                        g[1],
                        stats.force_max,
                        core.tip_xy(),
                    )
                    if adaptive:  # also the adapted bounds in force and the budget left
                        p = tank.params
                        recorder.record(*values, p.e_up, p.edot_low, tank.total)
                    else:
                        recorder.record(*values)
                    recorder.sample_scene(tick, env)  # the robot in 3-D, every pose_every
            # 5. Episode end: reset, forget the action, re-anchor the clock.
            if end is not None:
                if self._episode_end(core, end, tick, recorder):
                    break
                current, holding = None, True
                release = time.monotonic_ns()
                prev_start = None
                continue
            # 6. Deadline bookkeeping and sleep.
            done = time.monotonic_ns()
            work = done - now
            if len(work_us) < TIMING_CAP:
                work_us.append(min(work // 1000, I32_MAX))
            log.work_ns_sum += work
            if work > log.work_ns_max:
                log.work_ns_max = work
            release += TICK_NS  # this tick's deadline = the next tick's release
            lag = done - release
            if lag > 0:
                log.missed_deadline(lag)
                if lag > MAX_LAG_NS:
                    c["slips"] += 1
                    release = done
            slack = release - done > PUMP_SLACK_NS
            if slack or done - last_info_ns > INFO_MAX_WAIT_NS:
                # Live counters, answered in the slack; a loop that has had no slack for
                # INFO_MAX_WAIT_NS answers one anyway, so that an overloaded controller can
                # still be watched (at most one reply per INFO_MAX_WAIT_NS then).
                last_info_ns = done
                query = info_q.try_recv()
                if query is not None:
                    self._answer_info(query)
                elif recorder is not None and slack:
                    recorder.pump()
                if slack and release - time.monotonic_ns() > PUMP_SLACK_NS:
                    collect_if_due()  # the collector runs here, never inside a tick
            remaining = release - time.monotonic_ns()
            if remaining > 0:
                time.sleep(remaining / 1e9)
        self.loop_s = (time.monotonic_ns() - t_start) / 1e9

    def _publish_observation(self, core: ControlCore, pub: Any, seq: int) -> None:
        """Publish observation `seq` of the episode, signed, and tell the gate (once per policy
        period)."""
        t_obs = time.monotonic_ns()
        self.gate.publish(seq, t_obs)
        pub.put(
            protocol.encode_observation(
                seq, t_obs, core.episode, core.observation(), stream=self.stream, auth=self.auth
            )
        )
        self.log.c["observations_published"] += 1

    def _answer_info(self, query: Any) -> None:
        """Reply to a live-counters query with the summary so far (in the slack)."""
        with query:
            query.reply(self.keys["control_info"], json.dumps(self.summary(), default=float))

    def _episode_end(
        self, core: ControlCore, end: str, tick: int, recorder: EnergyRecorder | None
    ) -> bool:
        """Count the episode's end (``end``: its cause); True when it was the last one
        (``--episodes``), else the core is reset for the next episode and the gate told (the
        loop then forgets the action and re-anchors its clock)."""
        c = self.log.c
        c["episodes"] += 1
        c["successes"] += end == "success"
        self.log.episode_end[end] += 1
        if recorder is not None:
            recorder.marker(tick, f"episode {core.episode} end: {end}")
        if self.s.episodes is not None and c["episodes"] >= self.s.episodes:
            self.exit_reason = "episodes"
            return True
        core.episode += 1
        core.reset()
        self.gate.new_episode(core.episode)
        if recorder is not None:
            recorder.marker(tick, f"episode {core.episode} start", episode=core.episode)
        return False

    def summary(self, recorder=None) -> dict[str, Any]:
        """The counters (live while running: ``running`` true, times so far)."""
        running = self.wall_s is None
        if running and self.t_start_ns:
            self.loop_s = (time.monotonic_ns() - self.t_start_ns) / 1e9
        env = None if self.core is None else self.core.env
        out = {
            "settings": asdict(self.s),
            "tank_mode": None if env is None else env.tank_mode.value,
            "config": None if env is None else env.config.to_dict(),
            "auth": {
                "mode": "hmac-sha256" if self.auth.enabled else "none",
                "key_id": self.auth.key_id.hex() if self.auth.enabled else None,
            },
            "stream": f"{self.stream:016x}",
            "realtime": self.realtime,
            "memory_lock": self.memory_lock,
            "cpu_affinity": self.cpu_affinity,
            "running": running,
            "exit": None if running else self.exit_reason,
            "error": self.error,
            "wall_s": self.wall_s,
            "loop_s": self.loop_s,
            **self.log.counters(self.loop_s, self.gate.dropped),
            "tank": None if self.core is None else self.core.tank_summary(),
        }
        if not running:
            out["timing"] = self.timing_stats()
        if recorder is not None:
            out["rerun"] = {
                "sink": str(recorder.sink),
                "uri": recorder.uri,
                "path": None if recorder.path is None else str(recorder.path),
                "sends": recorder.sent,
                "dropped_jobs": recorder.dropped,
            }
        return out

    def timing_arrays(self) -> dict[str, np.ndarray]:
        """The raw timing samples (``deploy.ticklog``)."""
        return self.log.timing_arrays()

    def timing_stats(self) -> dict[str, Any]:
        """p50/p99/max (ms) of the raw timing samples."""
        return self.log.timing_stats()

    def write_timing(self, path: str | Path) -> None:
        self.log.write_timing(path)


def check_writable(path: str | os.PathLike[str] | None, option: str) -> None:
    """ValueError unless ``path`` can be written (its folder is made if missing); a file that
    is not there yet is created and removed again, one that is there is left as it is."""
    if path is None:
        return
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            with open(p, "ab"):
                pass
        else:
            with open(p, "xb"):
                pass
            p.unlink()
    except OSError as e:
        raise ValueError(f"{option} {path} is not writable: {e.strerror or e}") from None


def control(settings: ControlSettings, stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the control process; prints the summary as one JSON line and writes ``--summary``.

    Bad settings (a missing or open key file, an unwritable ``--summary``) raise ValueError
    before the loop starts. A run that fails still prints and writes its summary (``exit``
    ``error``), then raises."""
    settings.check_peer(settings.endpoint, settings.listen)
    parse_sink(settings.rerun)
    check_writable(settings.summary, "--summary")
    check_writable(settings.timing, "--timing")
    from deploy.auth import warn_insecure

    controller = Controller(settings, stop)
    if not controller.auth.enabled:
        warn_insecure("actions and observations", "have its actions applied to the robot")
    failure: BaseException | None = None
    try:
        summary = controller.run()
    except BaseException as e:  # re-raised below, once the counters are saved
        failure = e
        controller.exit_reason = "error"
        controller.error = f"{type(e).__name__}: {e}"
        if controller.t_start_ns:
            controller.loop_s = (time.monotonic_ns() - controller.t_start_ns) / 1e9
        controller.wall_s = controller.loop_s
        summary = controller.summary()
    text = json.dumps(summary, default=float)
    print(text, flush=True)  # first: the counters survive a failing write below
    if settings.timing:
        controller.write_timing(settings.timing)
    if settings.summary:
        path = Path(settings.summary)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    if failure is not None:
        raise failure
    return summary

"""The 1 kHz control process (``passive-rl control``).

A :class:`maze.env.PassiveMazeEnv` (config ``eb6-ef5`` by default: ``E_up`` 6 J,
``Edot_low`` -0.5 W) stands in for the robot and advances in real time: one
``env.run_ticks(1)`` per 1 ms deadline (``time.sleep`` to the deadline, never a busy
wait). ``--layer on`` runs the tank as the passivity layer (``filter``), ``--layer off`` only
monitors it (``monitor``): the same impedance law, tank rules and constraint checks as
training.

Per policy period (``--policy-rate``, default 10 Hz = 100 ticks) the controller publishes the
observation, signed with the deployment key (``--key FILE``, see ``deploy.protocol``); it never
waits on the network: every tick it takes at most ``DRAIN_PER_TICK`` payloads from the action
subscriber's bounded ring (``RingChannel(ACTION_RING)``, ``try_recv``), checks each one's size
before copying it, verifies its MAC and keeps the newest valid action. Whatever is left waits
for the next tick, so a flood costs a tick at most ``DRAIN_PER_TICK`` checks. The ring is
larger than what Zenoh's per-peer rate limit lets all peers together put into it between two
ticks (``deploy.transport``), so junk cannot push an authenticated action out of it before the
loop has seen it; and every dropped payload is seen and counted.

Scheduling (``--realtime``, default ``auto``): where the process may (root, CAP_SYS_NICE or an
RLIMIT_RTPRIO), the loop thread runs under SCHED_FIFO, so ordinary threads and processes --
Zenoh's own receive threads working through a flood among them -- cannot delay its ticks; see
:func:`realtime_scheduling` for the guards; the process's memory is locked (:func:`locked_memory`),
so that no tick waits for a page; and the loop thread is pinned to one CPU (``--cpu``, default
the last one the process may use: :func:`pinned_cpu`), so that it is never migrated between
ticks. The summary says what was obtained (``realtime``, ``memory_lock``, ``cpu_affinity``),
and a line on stderr at start says when any of them was not.
The garbage collector does not run on its own during the loop (:func:`paused_gc`): the heap is
frozen when the loop starts, and a collection that falls due runs in the slack before a
deadline, never inside a tick.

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

Summary counters (printed as one JSON line at the end, ``--summary PATH`` also writes them):
``ticks``, ``ticks_per_s``, ``missed_deadlines`` (ticks that finished after their 1 ms
deadline), ``late_over_1ms``, ``slips`` (more than 20 ms behind: clock re-anchored),
``tick_work_us``, ``observations_published``, ``payloads_received``, ``actions_applied``,
``action_age_ms``, ``policy_versions``, ``hold_ticks``, ``holds_entered``,
``hold_ticks_trailing`` (the current hold streak), ``dropped`` (by reason: the protocol's,
among them ``unauthenticated``, ``wrong_key``, ``bad_mac``, and the gate's, among them
``replay``), ``dropped_total``, ``drain_limit_ticks`` (ticks that met ``DRAIN_PER_TICK``),
``auth`` (``hmac-sha256`` with the key id, or ``none``), ``stream``, ``realtime``,
``memory_lock``, ``cpu_affinity``, ``error``,
``episodes``,
``successes``, ``episode_end`` (by cause), ``violation_ticks`` (force/tank/flow),
``filter_interventions``, ``tank`` (``energy``: the energy left of the budget, ``e_up`` and
``edot_low``: the config's tank, for a self-adaptive one (``ad<B>``, ``ad<B>-ef<F>``,
docs/design/ADAPTIVE_TANK.md) its outer budget and flow bound; a self-adaptive tank adds the
adapted ``level`` and ``flow_limit`` in force, the ``working`` tank and the ``reserve``, the
``contact`` measure, and the range of the level and flow limit over the run's ``decisions``);
in the final summary also ``timing`` (percentiles, below).

Timing (``timing`` in the final summary; ``--timing PATH`` also writes the raw arrays as an
.npz): ``tick_period_ns`` (time between the starts of two consecutive ticks; the pair
around an episode reset is left out, it re-anchors the clock), ``action_tick``,
``obs_to_action_ns`` (observation published -> its action applied, on the controller's
clock, so quantised to the tick: this is what the robot sees), ``inference_ns`` (the
server's ``t_send - t_recv``) and ``obs_to_server_ns`` (the server's ``t_recv`` minus
``t_obs``: the observation's way to the server, meaningful only where both processes read
the same clock, i.e. run on one machine) per applied action, and ``action_age_us`` (age of
the action in force, every tick that does not hold). The summary reports p50/p99/max of the
period, of its error ``|period - 1 ms|``, of observation-to-action and of the action age. At most
``TIMING_CAP`` ticks are kept (about 33 min); later ticks are counted, not stored.

The summary is written even when the run fails (``exit`` is then ``error`` and ``error`` says
why); ``--summary`` and ``--timing`` are checked to be writable before the run starts.

Episodes end as in the env: on reaching the goal (checked at the policy rate), on an enforced
violation (``eb6-ef5`` enforces force, budget and flow; with the layer on only force can fire),
or at the time limit (``--max-episode-s``); then the env is reset and the deadline clock
re-anchored (a reset is not a missed deadline), and actions for the old episode are dropped.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import secrets
import sys
import threading
import time
from array import array
from collections import Counter, OrderedDict
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deploy import protocol

if TYPE_CHECKING:  # the env is imported where it is built, to keep this module light
    from maze.env import StepStats
    from passivity import ImpedanceGains

TICK_NS = 1_000_000
#: Behind the schedule by more than this, the deadline clock is re-anchored (a "slip").
MAX_LAG_NS = 20 * TICK_NS
#: The recorder, an info reply or the garbage collector may use the slack before a deadline
#: only when this much is left.
PUMP_SLACK_NS = 400_000
#: Capacity of the action subscriber's ring; Zenoh keeps the newest when it is full.
ACTION_RING = 64
#: Payloads checked per tick at most: bounds the time a flood can take from one tick.
DRAIN_PER_TICK = 24
#: SCHED_FIFO priority of the loop thread (``--realtime``): above every ordinary thread, below
#: the kernel's own real-time threads (50 and up).
RT_PRIORITY = 10
#: CPU seconds the real-time loop may run without sleeping before the kernel stops it.
RT_CPU_LIMIT_S = 2.0
#: Raw per-tick timing samples kept (8 + 4 bytes a tick).
TIMING_CAP = 2_000_000
_I32_MAX = (1 << 31) - 1


@dataclass
class ControlSettings:
    layer: bool = True
    policy_rate: float = 10.0
    duration: float | None = None
    episodes: int | None = None
    max_action_age_ms: float | None = None  # None: 2.5 policy periods (250 ms at 10 Hz)
    max_episode_s: float = 20.0
    config: str = "eb6-ef5"
    seed: int = 0
    endpoint: str = protocol.DEFAULT_ENDPOINT
    prefix: str = protocol.DEFAULT_PREFIX
    listen: str | None = None  # optional endpoint of its own, e.g. for info queries
    rerun: str | None = None
    summary: str | None = None
    timing: str | None = None  # .npz of the raw per-tick / per-action timing arrays
    key: str | None = None  # the deployment key file (deploy.auth); required unless insecure
    insecure_no_auth: bool = False  # unsigned observations, actions accepted from anyone
    allow_remote: bool = False  # endpoints off the loopback interface
    realtime: str = "auto"  # SCHED_FIFO for the loop: "auto" (if permitted), "on", "off"
    cpu: int | None = None  # CPU the loop thread is pinned to (None: the last one allowed)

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
        if self.realtime not in ("auto", "on", "off"):
            raise ValueError(f"--realtime={self.realtime!r} must be auto, on or off")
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

    def message_auth(self) -> protocol.MessageAuth:
        """The signer/verifier of this run: the key of ``key``, or none with
        ``insecure_no_auth``; ValueError when neither (or both) is given."""
        from deploy.protocol import load_message_auth

        return load_message_auth(self.key, self.insecure_no_auth, self.prefix)


def _tight_timer_slack(slack_ns: int = 10_000) -> bool:
    """Linux: shrink this thread's timer slack (default 50 us) so that ``time.sleep`` wakes
    closer to the deadline (measured here: overshoot p50 about 130 us -> 25 us). Best effort."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        return ctypes.CDLL(None).prctl(29, slack_ns, 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


@contextlib.contextmanager
def paused_gc() -> Iterator[None]:
    """Inside the block the garbage collector runs only where :func:`collect_if_due` is called.

    What exists on entry is collected once and frozen (``gc.freeze``), so later collections
    walk only what is new; automatic collection is off, so none can start in the middle of a
    tick or an answer (a collection after a burst of allocations takes from tens of
    microseconds to milliseconds). Process-wide: the caller picks the moments for all threads.
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        gc.unfreeze()


def collect_if_due() -> int | None:
    """Run the collection the automatic collector would have run by now (by ``gc``'s counts
    and thresholds), if any; its generation, else None."""
    c0, c1, c2 = gc.get_count()
    t0, t1, t2 = gc.get_threshold()
    if t0 <= 0 or c0 <= t0:
        return None
    gen = 0
    if c1 > t1:
        gen = 2 if c2 > t2 else 1
    gc.collect(gen)
    return gen


@contextlib.contextmanager
def locked_memory(mode: str = "auto") -> Iterator[str]:
    """Keep the process's pages in RAM inside the block (``mlockall``, Linux), so that no tick
    waits for a page to come back from swap or for a first touch of a lazily mapped page.
    ``MCL_FUTURE`` (later allocations too) only where ``RLIMIT_MEMLOCK`` is unlimited, since
    with a finite limit it would make allocations past it fail; else ``MCL_CURRENT``. "off"
    does not try; "auto" and "on" report what they got (a failure here is not fatal: the loop
    still runs, and the summary says so). Yields the outcome for the summary."""
    if mode == "off":
        yield "off"
        return
    try:
        import ctypes
        import resource

        libc = ctypes.CDLL(None, use_errno=True)
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    except (ImportError, AttributeError, OSError) as e:
        yield f"not locked ({e})"
        return
    mcl_current, mcl_future = 1, 2  # <sys/mman.h> on Linux
    flags = mcl_current | (mcl_future if soft == resource.RLIM_INFINITY else 0)
    if libc.mlockall(flags) != 0:
        yield f"not locked ({os.strerror(ctypes.get_errno())})"
        return
    try:
        yield "locked" if flags & mcl_future else "locked (current pages)"
    finally:
        libc.munlockall()


@contextlib.contextmanager
def realtime_scheduling(mode: str = "auto", priority: int = RT_PRIORITY) -> Iterator[str]:
    """Run the calling thread under SCHED_FIFO at ``priority`` inside the block (Linux).

    The 1 kHz loop then preempts every ordinary thread on its core, Zenoh's receive threads
    included, so that a flood or a busy machine costs it much less. Guards: threads the loop
    thread starts do not inherit the policy (``SCHED_RESET_ON_FORK``), and ``RLIMIT_RTTIME``
    stops a loop that would run ``RT_CPU_LIMIT_S`` of CPU without once sleeping (SIGXCPU, then
    SIGKILL), so a hung real-time thread cannot keep a core to itself. ``mode`` "auto" falls
    back to ordinary scheduling when not permitted (no CAP_SYS_NICE / RLIMIT_RTPRIO), "on"
    raises ValueError then, "off" does not try. Yields what was obtained, for the summary."""
    if mode == "off":
        yield "off"
        return
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_RTTIME)
    except (ImportError, AttributeError, OSError) as e:
        if mode == "on":
            raise ValueError(f"--realtime on: not available here ({e})") from None
        yield f"unavailable ({e})"
        return
    limit = int(RT_CPU_LIMIT_S * 1e6)  # microseconds
    new_hard = limit * 2 if hard == resource.RLIM_INFINITY else min(hard, limit * 2)
    try:
        # The guard first, then the policy it guards.
        resource.setrlimit(resource.RLIMIT_RTTIME, (min(limit, new_hard), new_hard))
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        with contextlib.suppress(OSError, ValueError):
            resource.setrlimit(resource.RLIMIT_RTTIME, (soft, hard))
        reason = getattr(e, "strerror", None) or str(e)
        if mode == "on":
            raise ValueError(f"--realtime on: SCHED_FIFO not available here ({reason})") from None
        yield f"unavailable ({reason})"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        with contextlib.suppress(OSError, ValueError):
            resource.setrlimit(resource.RLIMIT_RTTIME, (soft, hard))


@contextlib.contextmanager
def pinned_cpu(mode: str = "auto", cpu: int | None = None) -> Iterator[str]:
    """Pin the calling thread to one CPU inside the block (Linux ``sched_setaffinity``).

    A pinned loop thread keeps its caches and is never migrated between two ticks; under
    SCHED_FIFO it preempts whatever else runs on that CPU. ``cpu`` None takes the last CPU
    this process may use (the first one takes most device interrupts on a default Linux);
    with only one allowed there is nothing to choose and nothing is pinned. ``mode`` is the
    loop's ``--realtime``: "off" does not pin, "on" raises ValueError when pinning fails.
    Yields what was obtained, for the summary. ValueError for a CPU the process may not use.
    """
    if mode == "off":
        yield "off"
        return
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError) as e:
        if mode == "on" or cpu is not None:
            raise ValueError(f"--cpu: CPU affinity not available here ({e})") from None
        yield f"unavailable ({e})"
        return
    if cpu is not None and cpu not in allowed:
        raise ValueError(f"--cpu={cpu} is not one of the CPUs this process may use: {allowed}")
    if cpu is None:
        if len(allowed) < 2:
            yield f"not pinned (one CPU allowed: {allowed[0]})"
            return
        cpu = allowed[-1]
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        if mode == "on":
            raise ValueError(f"--realtime on: cannot pin the loop to CPU {cpu} ({e})") from None
        yield f"unavailable ({e.strerror})"
        return
    try:
        yield f"cpu {cpu}"
    finally:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, allowed)


class ActionGate:
    """Decides whether an action payload may be applied; counts every drop by reason.

    Beyond the protocol checks (size, format, MAC under ``auth``), an action must answer an
    observation this controller published (same ``stream``, ``seq`` and ``t_obs_ns``; the last
    ``memory`` are remembered), of the current episode, for a ``seq`` above the last accepted
    one (a second copy of an accepted action is a ``replay``, an older one ``out_of_order``),
    and not be older than ``max_age_ns`` on arrival.
    """

    def __init__(
        self,
        max_age_ns: int,
        memory: int = 64,
        *,
        auth: protocol.MessageAuth = protocol.NO_AUTH,
        stream: int = 0,
    ) -> None:
        self.max_age_ns = int(max_age_ns)
        self.memory = memory
        self.auth = auth
        self.stream = stream
        self.published: OrderedDict[int, int] = OrderedDict()
        self.accepted: OrderedDict[int, None] = OrderedDict()
        self.episode = 0
        self.last_seq = -1
        self.dropped: Counter[str] = Counter()

    def publish(self, seq: int, t_obs_ns: int) -> None:
        self.published[seq] = t_obs_ns
        while len(self.published) > self.memory:
            self.published.popitem(last=False)

    def new_episode(self, episode: int) -> None:
        self.episode = episode

    def oversized(self, n_bytes: int) -> bool:
        """Count and refuse a payload by its size alone (before it is copied out of Zenoh)."""
        if n_bytes > protocol.MAX_PAYLOAD:
            self.dropped["oversized"] += 1
            return True
        return False

    def offer(self, payload: bytes, now_ns: int) -> protocol.Action | None:
        if self.oversized(len(payload)):
            return None
        try:
            act = protocol.decode_action(payload, self.auth)
        except protocol.ProtocolError as e:
            self.dropped[e.reason] += 1
            return None
        if act.stream != self.stream or self.published.get(act.seq) != act.t_obs_ns:
            self.dropped["unknown_seq"] += 1
            return None
        if act.episode != self.episode:
            self.dropped["wrong_episode"] += 1
            return None
        if act.seq <= self.last_seq:
            self.dropped["replay" if act.seq in self.accepted else "out_of_order"] += 1
            return None
        if now_ns - act.t_obs_ns > self.max_age_ns:
            self.dropped["stale"] += 1
            return None
        self.last_seq = act.seq
        self.accepted[act.seq] = None
        while len(self.accepted) > self.memory:
            self.accepted.popitem(last=False)
        return act


class ControlCore:
    """The simulated robot and its impedance/tank loop, one tick at a time (no clock, no I/O)."""

    def __init__(
        self,
        config: str = "eb6-ef5",
        layer: bool = True,
        seed: int = 0,
        ticks_per_policy: int = 100,
    ) -> None:
        from maze.env import PassiveMazeEnv
        from passivity import TankMode

        mode = TankMode.FILTER if layer else TankMode.MONITOR
        self.env = PassiveMazeEnv(config, tank_mode=mode, ticks_per_step=ticks_per_policy)
        self.adaptive = self.env.config.adaptive is not None
        # A self-adaptive tank's decisions (reset and fresh actions: where it adapts) and the
        # range of its level [J] and flow limit [W] over them.
        self.decisions = 0
        self.level_range = [math.inf, -math.inf]
        self.flow_limit_range = [math.inf, -math.inf]
        self.seed = seed
        self.episode = 0
        self.reset()

    @property
    def commanded(self) -> ImpedanceGains | None:
        """The gains the next tick is asked to apply (``PassiveMazeEnv.commanded_gains``)."""
        return self.env.commanded_gains

    def reset(self) -> np.ndarray:
        """Reset the env for the current episode (seed ``seed + episode``); holds its gains."""
        obs, _ = self.env.reset(seed=self.seed + self.episode)
        self.episode_ticks = 0
        self._decided()
        return obs

    def apply(self, action: np.ndarray) -> None:
        """A fresh normalised action, with ``PassiveMazeEnv.step``'s setpoint semantics (a
        self-adaptive tank adapts its level and flow limit here)."""
        from maze.wrappers import to_physical

        self.env.command(to_physical(action))
        self._decided()

    def _decided(self) -> None:
        if self.adaptive:
            p = self.env.tank.params
            self.decisions += 1
            lo, hi = self.level_range
            self.level_range = [min(lo, p.e_up), max(hi, p.e_up)]
            lo, hi = self.flow_limit_range
            self.flow_limit_range = [min(lo, p.edot_low), max(hi, p.edot_low)]

    def tank_summary(self) -> dict[str, Any]:
        """The tank for the summary: the energy left of the budget and the config's bounds (an
        adaptive tank's outer ones); a self-adaptive tank adds the adapted level and flow limit
        in force, its working tank, reserve and contact measure, and their ranges so far."""
        env, tank = self.env, self.env.tank
        out: dict[str, Any] = {
            "energy": tank.total,
            "e_up": env.config.tank.e_up,
            "edot_low": env.config.tank.edot_low,
        }
        if self.adaptive:
            out.update(
                level=tank.params.e_up,
                flow_limit=tank.params.edot_low,
                working=tank.energy,
                reserve=tank.reserve,
                contact=tank.contact,
                decisions=self.decisions,
                level_range=list(self.level_range),
                flow_limit_range=list(self.flow_limit_range),
            )
        return out

    def hold(self) -> None:
        """No new displacement; the commanded stiffness becomes the applied one."""
        self.env.hold()

    def tick(self) -> StepStats:
        """One 1 ms control tick; its stats."""
        stats = self.env.run_ticks(1)
        self.episode_ticks += 1
        return stats

    def observation(self) -> np.ndarray:
        """The env's observation of the present state (float32, 9)."""
        return self.env.observation()

    def tip_xy(self) -> np.ndarray:
        return self.env.data.site_xpos[self.env.scene.tip_site][:2]

    def in_goal(self) -> bool:
        lay = self.env.layout
        return bool(lay.in_goal(lay.to_maze(self.env.data.site_xpos[self.env.scene.tip_site])))


class Controller:
    """Real-time loop around :class:`ControlCore`, Zenoh I/O and the optional recorder."""

    def __init__(self, settings: ControlSettings, stop: threading.Event | None = None) -> None:
        from deploy.recording import parse_sink

        self.s = settings
        self.keys = protocol.keys(settings.prefix)
        self.auth = settings.message_auth()  # before anything starts: a bad key file fails here
        # A fresh random id per run: actions must echo it, so none recorded from an earlier run
        # (same seq numbers, same key) can be played back into this one.
        self.stream = secrets.randbits(64) | 1
        self.rerun_sink = parse_sink(settings.rerun)
        self.stop = stop or threading.Event()
        self.c: Counter[str] = Counter()
        self.violations: Counter[str] = Counter()
        self.episode_end: Counter[str] = Counter()
        self.versions: set[int] = set()
        self.age_sum_ms = 0.0
        self.age_max_ms = 0.0
        self.max_lag_ms = 0.0
        self.last_applied_tick = -1
        self.hold_trailing = 0
        self.exit_reason = "stopped"
        self.loop_s = 0.0
        self.work_ns_sum = 0
        self.work_ns_max = 0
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
        # Raw timing samples (see the module docstring).
        self.periods = array("q")
        self.wake_late_us = array("i")  # tick start after its release (sleep overshoot)
        self.work_us = array("i")  # tick start to tick end
        self.ages_us = array("i")
        self.action_tick = array("q")
        self.obs_to_action = array("q")
        self.inference = array("q")
        self.obs_to_server = array("q")

    def run(self) -> dict[str, Any]:
        """Run until ``--duration``, ``--episodes``, ``stop`` or SIGINT/SIGTERM; the summary."""
        from deploy.transport import stop_on_signals

        with stop_on_signals(self.stop):
            return self._run()

    def _run(self) -> dict[str, Any]:
        import zenoh

        from deploy.recording import EnergyRecorder
        from deploy.transport import check_port_free, publisher_qos, session_config
        from maze.config import VIOLATION_TYPES

        s = self.s
        tpp = s.ticks_per_policy
        core = ControlCore(s.config, s.layer, s.seed, tpp)
        env = core.env
        cfg = env.config
        self.core = core
        max_ep_ticks = max(1, round(s.max_episode_s * 1000))
        enforced = cfg.enforce
        gate = self.gate
        auth, stream = self.auth, self.stream
        max_payload = protocol.MAX_PAYLOAD
        recorder = None
        if self.rerun_sink is not None:
            recorder = EnergyRecorder(
                self.rerun_sink,
                flow_limit=cfg.tank.edot_low,
                force_limit=cfg.force_limit,
                e_up=cfg.tank.e_up,
                e_low=cfg.tank.e_low,
                adaptive=core.adaptive,
            )
        tank = env.tank
        adaptive = core.adaptive
        c = self.c
        seq = 0
        tick = 0
        current: protocol.Action | None = None
        holding = True
        periods, ages_us = self.periods, self.ages_us
        wake_late, work_us = self.wake_late_us, self.work_us
        prev_start = None  # start of the previous tick (None after a reset)
        t_wall0 = time.monotonic()
        listen = [s.listen] if s.listen else []
        for endpoint in listen:
            check_port_free(endpoint)
        conf = session_config(
            connect=[s.endpoint], listen=listen, prefix=s.prefix, allow_remote=s.allow_remote
        )
        try:
            session_cm = zenoh.open(conf)
        except zenoh.ZError as e:
            raise ValueError(
                f"cannot open the Zenoh session (connect {s.endpoint}, listen "
                f"{listen}): {str(e).splitlines()[0][:200]}"
            ) from None
        with session_cm as session, contextlib.ExitStack() as loop_scope:
            pub = session.declare_publisher(self.keys["obs"], **publisher_qos())
            sub = session.declare_subscriber(
                self.keys["action"], zenoh.handlers.RingChannel(ACTION_RING)
            )
            info_q = session.declare_queryable(
                self.keys["control_info"], zenoh.handlers.RingChannel(4)
            )
            if recorder is not None:
                recorder.marker(0, "episode 0 start", episode=0)
            _tight_timer_slack()
            # Memory first: mlockall faults every page in, which takes long enough to trip the
            # real-time CPU limit (RLIMIT_RTTIME, SIGXCPU) if it ran under SCHED_FIFO.
            self.memory_lock = loop_scope.enter_context(locked_memory(s.realtime))
            self.cpu_affinity = loop_scope.enter_context(pinned_cpu(s.realtime, s.cpu))
            self.realtime = loop_scope.enter_context(realtime_scheduling(s.realtime))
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
            loop_scope.enter_context(paused_gc())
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
                    wake_late.append(min(max(now - release, 0) // 1000, _I32_MAX))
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
                    c["actions_applied"] += 1
                    c["recoveries"] += newest.recovery
                    self.versions.add(newest.policy_version)
                    age_ns = now - newest.t_obs_ns
                    age = age_ns / 1e6
                    self.age_sum_ms += age
                    self.age_max_ms = max(self.age_max_ms, age)
                    self.last_applied_tick = tick
                    if len(self.action_tick) < TIMING_CAP:
                        self.action_tick.append(tick)
                        self.obs_to_action.append(age_ns)
                        self.inference.append(newest.t_send_ns - newest.t_recv_ns)
                        self.obs_to_server.append(newest.t_recv_ns - newest.t_obs_ns)
                # 2. Hold on a stale or missing action.
                if current is None or now - current.t_obs_ns > gate.max_age_ns:
                    if not holding:
                        core.hold()
                        holding = True
                        c["holds_entered"] += 1
                    c["hold_ticks"] += 1
                    self.hold_trailing += 1
                else:
                    self.hold_trailing = 0
                    if len(ages_us) < TIMING_CAP:  # age of the action in force
                        ages_us.append(min((now - current.t_obs_ns) // 1000, _I32_MAX))
                # 3. Observation at the policy rate (and the goal check).
                end = None
                if core.episode_ticks % tpp == 0:
                    if core.episode_ticks and core.in_goal():
                        end = "success"
                    else:
                        seq += 1
                        t_obs = time.monotonic_ns()
                        gate.publish(seq, t_obs)
                        pub.put(
                            protocol.encode_observation(
                                seq,
                                t_obs,
                                core.episode,
                                core.observation(),
                                stream=stream,
                                auth=auth,
                            )
                        )
                        c["observations_published"] += 1
                # 4. One control tick.
                if end is None:
                    stats = core.tick()
                    tick += 1
                    c["ticks"] += 1
                    c["filter_interventions"] += stats.interventions
                    for k in VIOLATION_TYPES:
                        if getattr(stats, k):
                            self.violations[k] += 1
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
                # 5. Episode end: reset, forget the action, re-anchor the clock.
                if end is not None:
                    c["episodes"] += 1
                    c["successes"] += end == "success"
                    self.episode_end[end] += 1
                    if recorder is not None:
                        recorder.marker(tick, f"episode {core.episode} end: {end}")
                    if s.episodes is not None and c["episodes"] >= s.episodes:
                        self.exit_reason = "episodes"
                        break
                    core.episode += 1
                    core.reset()
                    gate.new_episode(core.episode)
                    current, holding = None, True
                    if recorder is not None:
                        recorder.marker(tick, f"episode {core.episode} start", episode=core.episode)
                    release = time.monotonic_ns()
                    prev_start = None
                    continue
                # 6. Deadline bookkeeping and sleep.
                done = time.monotonic_ns()
                work = done - now
                if len(work_us) < TIMING_CAP:
                    work_us.append(min(work // 1000, _I32_MAX))
                self.work_ns_sum += work
                if work > self.work_ns_max:
                    self.work_ns_max = work
                release += TICK_NS  # this tick's deadline = the next tick's release
                lag = done - release
                if lag > 0:
                    c["missed_deadlines"] += 1
                    self.max_lag_ms = max(self.max_lag_ms, lag / 1e6)
                    if lag > TICK_NS:
                        c["late_over_1ms"] += 1
                    if lag > MAX_LAG_NS:
                        c["slips"] += 1
                        release = done
                if release - done > PUMP_SLACK_NS:
                    query = info_q.try_recv()
                    if query is not None:  # live counters, answered in the slack only
                        with query:
                            query.reply(
                                self.keys["control_info"], json.dumps(self.summary(), default=float)
                            )
                    elif recorder is not None:
                        recorder.pump()
                    if release - time.monotonic_ns() > PUMP_SLACK_NS:
                        collect_if_due()  # the collector runs here, never inside a tick
                remaining = release - time.monotonic_ns()
                if remaining > 0:
                    time.sleep(remaining / 1e9)
            self.loop_s = (time.monotonic_ns() - t_start) / 1e9
        self.wall_s = time.monotonic() - t_wall0
        if recorder is not None:
            recorder.close()
        return self.summary(recorder)

    def summary(self, recorder=None) -> dict[str, Any]:
        """The counters (live while running: ``running`` true, times so far)."""
        c = self.c
        running = self.wall_s is None
        if running and self.t_start_ns:
            self.loop_s = (time.monotonic_ns() - self.t_start_ns) / 1e9
        ticks = c["ticks"]
        applied = c["actions_applied"]
        env = None if self.core is None else self.core.env
        dropped = dict(self.gate.dropped)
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
            "ticks": ticks,
            "ticks_per_s": ticks / self.loop_s if self.loop_s > 0 else None,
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

"""Real-time helpers of the 1 kHz control loop (``deploy.controller``) and the policy server.

Scheduling (``--realtime``, default ``auto``): where the process may (root, CAP_SYS_NICE or an
RLIMIT_RTPRIO), the loop thread runs under SCHED_FIFO, so ordinary threads and processes --
Zenoh's own receive threads working through a flood among them -- cannot delay its ticks; see
:func:`realtime_scheduling` for the guards; the process's memory is locked (:func:`locked_memory`),
so that no tick waits for a page; and the loop thread is pinned to one CPU (``--cpu``, default
the last one the process may use: :func:`pinned_cpu`), so that it is never migrated between
ticks. Each of these yields what it obtained, for the summary (``realtime``, ``memory_lock``,
``cpu_affinity``). :func:`tight_timer_slack` shrinks the thread's timer slack, so that a sleep
wakes closer to its deadline.

The garbage collector does not run on its own inside :func:`paused_gc`: the heap is frozen on
entry, and a collection that falls due runs only where the caller calls
:func:`collect_if_due` (the loop: in the slack before a deadline, never inside a tick).
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Iterator
from typing import Literal, get_args

#: How a thread asks for real-time scheduling (``--realtime``): where permitted, or fail if
#: not, or never.
RealtimeMode = Literal["auto", "on", "off"]
REALTIME_MODES: tuple[RealtimeMode, ...] = get_args(RealtimeMode)
#: SCHED_FIFO priority of the loop thread (``--realtime``): above every ordinary thread, below
#: the kernel's own real-time threads (50 and up).
RT_PRIORITY = 10
#: CPU seconds the real-time loop may run without sleeping before the kernel stops it.
RT_CPU_LIMIT_S = 2.0


def tight_timer_slack(slack_ns: int = 10_000) -> bool:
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

"""The policy server's threads (`deploy.server.PolicyServer` on an open Zenoh session): the
serving thread, the info thread and the checkpoint watch, started, awaited and ended by
`run_threads`.

Serving thread: it blocks in the subscriber's receive, so an observation is taken up as soon as
Zenoh hands it over (no polling interval), and where the process may (``realtime``, as
``control --realtime``) it runs under SCHED_FIFO ``SERVE_RT_PRIORITY``, below the control
loop, so that other work on the machine does not preempt an answer half-way (on the 2-core
test machine this took the policy's p99 from about 1.6 ms to 0.3-0.5 ms). After a pass that met
``OBS_DRAIN`` (a flood) it sleeps ``FLOOD_PAUSE_S``, so that it leaves the core to the others.
The info queryable has a thread of its own, answering at most one query per
``INFO_MIN_INTERVAL_S``; the main thread only waits for the end (SIGINT/SIGTERM, ``duration``,
``stop``) and then wakes the two with a message of the session to itself. While serving, the
garbage collector runs only in the serving thread right after an answer has gone out, and only
on what was allocated since the start (``deploy.realtime.paused_gc``).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

from deploy.transport import publisher_qos

#: The server these threads serve: a `deploy.server.PolicyServer` (not imported: the server
#: module starts these threads).
PolicyServer = Any

#: Capacity of the observation subscriber's ring; Zenoh keeps the newest when it is full.
OBS_RING = 128
#: Payloads verified per pass at most (the pass then answers the newest valid one).
OBS_DRAIN = 64
#: Shortest time between two info replies: a flood of queries costs the serving thread at most
#: this share of the interpreter (the queryable's ring keeps the newest few, the rest are lost).
INFO_MIN_INTERVAL_S = 0.002
#: SCHED_FIFO priority of the serving thread where permitted: below the control loop's
#: (``deploy.realtime.RT_PRIORITY``), so that on a shared machine the loop still comes first.
SERVE_RT_PRIORITY = 9
#: Pause of the serving thread after a pass that met ``OBS_DRAIN`` (seconds).
FLOOD_PAUSE_S = 0.0002
#: How long the end of ``serve`` waits for each of its threads.
JOIN_TIMEOUT_S = 30.0


def _answer_loop(
    server: PolicyServer,
    sub: Any,
    pub: Any,
    stop: threading.Event,
    realtime: str = "off",
    started: threading.Event | None = None,
) -> None:
    """The serving thread: wait for observations, answer the newest valid one of each pass.
    ``realtime``: this thread's scheduling (``deploy.realtime.realtime_scheduling``)."""
    from deploy.realtime import collect_if_due, realtime_scheduling

    counters = server.counters
    with realtime_scheduling(realtime, SERVE_RT_PRIORITY) as obtained:
        server.realtime = obtained
        if started is not None:
            started.set()
        while not stop.is_set():
            sample = sub.recv()  # blocks, without the interpreter lock, until one arrives
            newest, t_recv, taken = None, 0, 0
            while sample is not None:
                if stop.is_set():  # the wake-up at the end is not an observation
                    return
                t = time.monotonic_ns()
                obs = server.accept(sample.payload)
                if obs is not None:
                    if newest is not None:
                        counters["superseded"] += 1
                    newest, t_recv = obs, t
                taken += 1
                if taken == OBS_DRAIN:
                    break
                sample = sub.try_recv()
            if newest is not None:
                out = server.answer(newest, t_recv)
                if out is not None:
                    pub.put(out)
            # The collector's turn, for every thread of the process: the answer is out, and
            # the next observation is a policy period away.
            collect_if_due()
            if taken == OBS_DRAIN:
                # A flood: sleep a moment, so that a real-time thread leaves the core to the
                # others (Zenoh's receive threads among them) and never nears its CPU limit.
                time.sleep(FLOOD_PAUSE_S)


def _info_loop(server: PolicyServer, queryable: Any, stop: threading.Event) -> None:
    """The info thread: answer ``policy/info`` queries, at most one per ``INFO_MIN_INTERVAL_S``."""
    key = server.keys["info"]
    while not stop.is_set():
        query = queryable.recv()
        if stop.is_set():
            return
        server.counters["queries"] += 1
        with query:
            query.reply(key, json.dumps(server.info()))
        time.sleep(INFO_MIN_INTERVAL_S)


def run_threads(
    server: PolicyServer,
    session: Any,
    stop: threading.Event,
    duration: float | None,
    reload_s: float | None,
    realtime: str = "off",
) -> dict[str, Any]:
    """Serve on an open session: declare the key expressions, start the threads, say
    ``ready``, wait for the end (``stop`` or ``duration``), end the threads and say
    ``stopped``; the final info. A thread's failure ends the server and is raised here."""
    import zenoh

    deadline = None if duration is None else time.monotonic() + duration
    keys = server.keys
    sub = session.declare_subscriber(keys["obs"], zenoh.handlers.RingChannel(OBS_RING))
    queryable = session.declare_queryable(keys["info"], zenoh.handlers.RingChannel(8))
    pub = session.declare_publisher(keys["action"], **publisher_qos())
    failures: list[BaseException] = []
    serving = threading.Event()
    threads = _server_threads(
        server, sub, pub, queryable, stop, failures, serving, reload_s, realtime
    )
    from deploy.realtime import paused_gc

    # What exists now (torch, the agent, Zenoh's objects) lives for the whole run: frozen, a
    # collection while serving only walks what is new; and collections run only where the
    # serving thread calls for them, after an answer has gone out.
    with paused_gc():
        try:
            for t in threads:
                t.start()
            while not (serving.wait(0.1) or stop.is_set()):
                pass  # the ready line says how the serving thread is scheduled
            if failures:
                raise failures[0]
            _event(
                "ready",
                endpoint=server.endpoint,
                keys=keys,
                policy_version=server.policy_version,
                task=server.served.task,
                inference=server.served.engine,
                realtime=server.realtime,
                auth=server.info()["auth"],
            )
            _wait_for_end(stop, deadline)
        finally:
            # No thread outlives the session: one left running into interpreter exit can
            # abort it.
            stop.set()
            _wake(session, keys, threads)
    if failures:
        raise failures[0]
    info = server.info()
    _event(
        "stopped",
        **info["counters"],
        inference=info["inference"],
        inference_ms=server.inference_stats(),
    )
    return info


def _event(name: str, **fields: Any) -> None:
    """One JSON line on stdout: ``{"event": name, **fields}``."""
    print(json.dumps({"event": name, **fields}), flush=True)


def _server_threads(
    server: PolicyServer,
    sub: Any,
    pub: Any,
    queryable: Any,
    stop: threading.Event,
    failures: list[BaseException],
    serving: threading.Event,
    reload_s: float | None,
    realtime: str,
) -> list[threading.Thread]:
    """The serving, info and (with `reload_s`) checkpoint-watch threads, not started. A
    thread that fails adds its exception to `failures` and sets `stop`; `serving` is set
    once the serving thread runs."""

    def guarded(target: Callable[..., None], *args: Any) -> Callable[[], None]:
        def body() -> None:
            try:
                target(*args)
            except BaseException as e:  # ends the server; re-raised by the main thread
                failures.append(e)
                stop.set()

        return body

    def reloaded() -> None:
        if server.swap():
            _event("reloaded", policy_version=server.policy_version, inference=server.served.engine)

    threads = [
        threading.Thread(
            target=guarded(_answer_loop, server, sub, pub, stop, realtime, serving),
            daemon=True,
            name="policy-serve",
        ),
        threading.Thread(
            target=guarded(_info_loop, server, queryable, stop), daemon=True, name="policy-info"
        ),
    ]
    if reload_s is not None:
        threads.append(
            threading.Thread(
                target=guarded(server.watch, stop, reload_s, reloaded),
                daemon=True,
                name="checkpoint-watch",
            )
        )
    return threads


def _wait_for_end(stop: threading.Event, deadline: float | None) -> None:
    """Wait until `stop` is set or the monotonic `deadline` passes. The main thread only
    waits: it must stay free to run the signal handlers."""
    while not stop.is_set():
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            break
        stop.wait(0.5 if left is None else min(left, 0.5))


def _wake(session, keys: dict[str, str], threads: list[threading.Thread]) -> None:
    """End the serving and info threads, which block in their receives: a put and a query of
    the session to itself (to no other peer) reach them, they see ``stop`` set and return;
    then join all."""
    import zenoh

    local = zenoh.Locality.SESSION_LOCAL
    end = time.monotonic() + JOIN_TIMEOUT_S
    for t in threads:
        while t.is_alive() and time.monotonic() < end:
            if t.name == "policy-serve":
                session.put(keys["obs"], b"", allowed_destination=local)
            elif t.name == "policy-info":
                session.get(keys["info"], timeout=0.1, allowed_destination=local)
            t.join(timeout=0.1)

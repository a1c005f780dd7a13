"""Policy server: observations in, actions of the whole agent out (``passive-rl serve``).

The agent acts as in deployment: ``Agent.act(obs, deterministic=True)`` -- the task policy's
mode, the safety critic's check and, above ``eps_risk``, the recovery policy. Each action
echoes the observation's ``seq``, ``t_obs_ns``, ``episode`` and ``stream``, carries the policy
version and is signed with the deployment key (``--key FILE``; ``deploy.protocol``).

Only observations signed with the key are answered, each ``(episode, seq)`` of a stream once
and in order (``replay`` otherwise); every other payload is dropped and counted by reason. Per
pass the server takes at most ``OBS_DRAIN`` payloads from its subscriber's ring (``OBS_RING``,
larger than what Zenoh's per-peer rate limit lets in meanwhile, see ``deploy.transport``),
verifies each, and answers only the newest valid one (the others are counted as
``superseded``): an older one would only produce a stale action, and a flood of forgeries
cannot push the controller's observation out of the ring unseen.

The server listens on its endpoint; the controller connects. An info query on
``PREFIX/policy/info`` answers JSON: checkpoint, config, policy version, counters (read-only,
not authenticated).

Inference: the agent's acting networks are compiled into ``deploy.inference.CompiledPolicy``
(NumPy, buffers allocated once, checked against ``Agent.act`` when it is built), which answers
one observation in some tens of microseconds where torch takes some hundreds; a checkpoint whose
networks it cannot reproduce is served through torch instead (``inference`` in
``policy/info`` and the ``ready`` line says which, and why).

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

Hot switching: a background thread polls the checkpoint directory (``reload_s``, default 0.5 s;
``save_checkpoint`` replaces it atomically). When ``meta.json`` names other weights (SHA-256),
the new agent is loaded, compiled and warmed up in that thread and then swapped in as a whole;
an observation is answered entirely by the policy before or entirely by the one after the swap,
and actions then carry the new ``Agent.version``. A checkpoint that fails to load is counted
(``reload_errors``) and the old policy keeps serving.
"""

from __future__ import annotations

import json
import os
import threading
import time
from array import array
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from deploy import protocol
from deploy.transport import (
    PeerSettings,
    check_endpoint,
    check_port_free,
    publisher_qos,
    session_config,
    stop_on_signals,
)

#: Capacity of the observation subscriber's ring; Zenoh keeps the newest when it is full.
OBS_RING = 128
#: Payloads verified per pass at most (the pass then answers the newest valid one).
OBS_DRAIN = 64
#: Streams (control runs) whose last ``(episode, seq)`` is remembered for replay checks.
STREAM_MEMORY = 64
#: Shortest time between two info replies: a flood of queries costs the serving thread at most
#: this share of the interpreter (the queryable's ring keeps the newest few, the rest are lost).
INFO_MIN_INTERVAL_S = 0.002
#: Policy inference times kept (8 bytes each; about 28 h at 10 Hz); later ones are counted only.
INFERENCE_CAP = 1_000_000
#: ``policy/info`` reports percentiles over this many of the latest inference times.
INFO_WINDOW = 1024
#: SCHED_FIFO priority of the serving thread where permitted: below the control loop's
#: (``deploy.realtime.RT_PRIORITY``), so that on a shared machine the loop still comes first.
SERVE_RT_PRIORITY = 9
#: Pause of the serving thread after a pass that met ``OBS_DRAIN`` (seconds).
FLOOD_PAUSE_S = 0.0002
#: How long the end of ``serve`` waits for each of its threads.
JOIN_TIMEOUT_S = 30.0


@dataclass
class ServeSettings(PeerSettings):
    """The options of ``passive-rl serve`` (`run_server`; each field's docstring is its
    ``--help`` line), with those it shares with the control process
    (`deploy.transport.PeerSettings`: ``prefix``, ``key``, ``insecure_no_auth``,
    ``allow_remote``, keyword-only). ValueError for a duration or polling period out of
    range."""

    checkpoint: str
    """checkpoint directory (save_checkpoint)"""
    endpoint: str = protocol.DEFAULT_ENDPOINT
    """Zenoh endpoint to listen on"""
    duration: float | None = None
    """stop after this many seconds (default: until SIGINT/SIGTERM)"""
    reload_s: float = 0.5
    """poll the checkpoint this often [s] and hot-switch to changed weights (0 disables)"""
    task: Literal["maze", "peg-in-hole"] | None = None
    """serve only a policy trained on this task (maze, peg-in-hole; also at every hot switch);
    default: any, named in the ready line and policy/info"""

    def __post_init__(self) -> None:
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"--duration={self.duration} must be > 0")
        if not self.reload_s >= 0:
            raise ValueError(f"--reload-s={self.reload_s} must be >= 0")
        if self.task is not None:
            from maze.tasks import task

            task(self.task)  # ValueError naming the tasks


@dataclass(frozen=True)
class Served:
    """What answers observations: the agent, its checkpoint's meta, and its compiled acting
    path (None: served through torch, ``engine`` says why). Swapped as one object, so an
    answer never mixes two checkpoints."""

    agent: Any
    meta: dict[str, Any]
    policy: Any  # deploy.inference.CompiledPolicy | None
    engine: str

    @property
    def version(self) -> int:
        return int(self.agent.version)

    @property
    def task(self) -> str:
        """The task the policy was trained on (its run's metadata; older checkpoints: the
        maze). The control process must simulate the same one (``--task``)."""
        return str(((self.meta.get("extra") or {}).get("run") or {}).get("task", "maze"))


class PolicyServer:
    """Holds the agent and the counters; :meth:`handle` turns one payload into an action."""

    def __init__(
        self,
        checkpoint: str | os.PathLike[str],
        *,
        prefix: str = protocol.DEFAULT_PREFIX,
        endpoint: str = protocol.DEFAULT_ENDPOINT,
        auth: protocol.MessageAuth = protocol.NO_AUTH,
        task: str | None = None,
    ) -> None:
        import torch

        from deploy.inference import single_thread_blas

        torch.set_num_threads(1)  # share the cores with the 1 kHz process
        # The same for NumPy's BLAS, which the compiled policy runs on.
        single_thread_blas()
        self.checkpoint = str(Path(checkpoint).resolve())
        self.task = task  # the task a served policy must be of (None: any)
        self.served = self._load()
        self._pending: Served | None = None
        self.reloads = 0
        self.reload_errors = 0
        self.last_reload_error: str | None = None
        self.keys = protocol.keys(prefix)
        self.endpoint = endpoint
        self.auth = auth
        self.streams: OrderedDict[int, tuple[int, int]] = OrderedDict()
        self.started = time.time()
        self.counters: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.infer_ns_total = 0
        self.infer_ns_max = 0
        self.infer_ns = array("q")  # per answer: the policy alone, without the message checks
        self.realtime: str | None = None  # the serving thread's scheduling, once it runs

    @property
    def agent(self) -> Any:
        return self.served.agent

    @property
    def meta(self) -> dict[str, Any]:
        return self.served.meta

    @property
    def policy(self) -> Any:
        """The compiled acting path in use (None when the agent is served through torch)."""
        return self.served.policy

    def _load(self) -> Served:
        import numpy as np

        from deploy.inference import CompiledPolicy, InferenceMismatch
        from learner import CheckpointError, load_checkpoint

        agent, meta = load_checkpoint(self.checkpoint, device="cpu")
        # Any maze agent serves, whatever its critic sees; the wire carries 9 obs, 4 actions.
        dims = (agent.config.obs_dim, agent.config.act_dim)
        if dims != (protocol.OBS_DIM, protocol.ACT_DIM):
            raise CheckpointError(
                f"{self.checkpoint}: agent for obs_dim, act_dim = {dims}; the maze protocol "
                f"carries {protocol.OBS_DIM} observations and {protocol.ACT_DIM} actions"
            )
        zero = np.zeros(protocol.OBS_DIM, np.float32)
        try:
            policy = CompiledPolicy.from_agent(agent)
        except Exception as e:  # InferenceMismatch, or a layout that breaks the compiler
            # Slower but right: the agent's own code serves what this module cannot reproduce.
            reason = str(e) if isinstance(e, InferenceMismatch) else f"{type(e).__name__}: {e}"
            policy, engine = None, f"torch ({reason})"
            agent.act(zero, deterministic=True)  # warm-up: the first real answer is not slow
        else:
            engine = "numpy"
            for _ in range(8):  # warm-up of the buffers and the BLAS code paths
                policy.act(zero)
        served = Served(agent, meta, policy, engine)
        if self.task is not None and served.task != self.task:
            raise CheckpointError(
                f"{self.checkpoint}: a policy of the {served.task} task; this server serves "
                f"--task {self.task} only"
            )
        return served

    def _fingerprint(self) -> tuple[int, int, int]:
        st = os.stat(Path(self.checkpoint) / "meta.json")
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def watch(
        self, stop: threading.Event, period_s: float, on_loaded: Callable[[], None] | None = None
    ) -> None:
        """Poll the checkpoint; load changed weights for :meth:`swap` (runs in a thread).
        ``on_loaded`` is called after each successful load (the serving loop swaps there)."""
        # No fingerprint yet: the first look compares the checkpoint's weights with those
        # served, so a checkpoint replaced between the load and this thread's start is not
        # missed.
        last = None
        while not stop.wait(period_s):
            try:
                fp = self._fingerprint()
                if fp == last:
                    continue
                meta = json.loads((Path(self.checkpoint) / "meta.json").read_text())
            except (OSError, ValueError):
                continue  # mid-replace or being written: look again next time
            last = fp
            current = (self._pending or self.served).meta
            if meta.get("weights_sha256") == current.get("weights_sha256"):
                continue
            try:
                self._pending = self._load()
            except (ValueError, OSError, RuntimeError) as e:  # CheckpointError is a ValueError
                self.reload_errors += 1
                self.last_reload_error = str(e)
                continue
            if on_loaded is not None:
                on_loaded()

    def swap(self) -> bool:
        """Serve the agent the watcher loaded, if any. One assignment: an answer that is under
        way finishes with the policy it started with."""
        pending, self._pending = self._pending, None
        if pending is None:
            return False
        self.served = pending
        self.reloads += 1
        return True

    @property
    def policy_version(self) -> int:
        return self.served.version

    def accept(self, payload: bytes | Any) -> protocol.Observation | None:
        """The observation in ``payload`` (bytes or Zenoh bytes) if it may be answered; else
        None, counted by reason. Its size is checked before it is copied."""
        self.counters["observations"] += 1
        try:
            protocol.check_size(len(payload))
            raw = payload if isinstance(payload, (bytes, bytearray)) else payload.to_bytes()
            obs = protocol.decode_observation(raw, self.auth)
        except protocol.ProtocolError as e:
            self.dropped[e.reason] += 1
            return None
        # Replay: each stream's (episode, seq) only goes up. Checked after the MAC, so that
        # forgeries cannot move a stream's mark.
        order = (obs.episode, obs.seq)
        last = self.streams.get(obs.stream)
        if last is not None and order <= last:
            self.dropped["replay"] += 1
            return None
        self.streams[obs.stream] = order
        self.streams.move_to_end(obs.stream)
        while len(self.streams) > STREAM_MEMORY:
            self.streams.popitem(last=False)
        return obs

    def handle(self, payload: bytes) -> bytes | None:
        """The action payload answering an observation payload, or None if it was dropped."""
        t_recv = time.monotonic_ns()
        obs = self.accept(payload)
        if obs is None:
            return None
        return self.answer(obs, t_recv)

    def answer(self, obs: protocol.Observation, t_recv: int) -> bytes | None:
        """The signed action for an accepted observation (None if the agent refuses it)."""
        served = self.served  # once: a swap meanwhile does not mix two policies
        t0 = time.perf_counter_ns()
        try:
            if served.policy is not None:
                action, info = served.policy.act(obs.obs)
            else:
                action, info = served.agent.act(obs.obs, deterministic=True)
        except ValueError:  # the agent refuses e.g. a non-finite observation
            self.dropped["agent_refused"] += 1
            return None
        dt = time.perf_counter_ns() - t0
        self.infer_ns_total += dt
        if dt > self.infer_ns_max:
            self.infer_ns_max = dt
        if len(self.infer_ns) < INFERENCE_CAP:
            self.infer_ns.append(dt)
        self.counters["actions"] += 1
        self.counters["recoveries"] += bool(info["recovery"])
        return protocol.encode_action(
            obs,
            action,
            t_recv_ns=t_recv,
            t_send_ns=time.monotonic_ns(),
            policy_version=served.version,
            risk=info["risk"],
            recovery=info["recovery"],
            auth=self.auth,
        )

    def info(self) -> dict[str, Any]:
        n = self.counters["actions"]
        served = self.served
        return {
            "protocol_version": protocol.PROTOCOL_VERSION,
            "checkpoint": self.checkpoint,
            "config": served.meta.get("config"),
            "task": served.task,
            "checkpoint_counters": served.meta.get("counters"),
            "weights_sha256": served.meta.get("weights_sha256"),
            "policy_version": served.version,
            "inference": served.engine,
            "realtime": self.realtime,
            "reloads": self.reloads,
            "reload_errors": self.reload_errors,
            "last_reload_error": self.last_reload_error,
            "endpoint": self.endpoint,
            "keys": self.keys,
            "auth": {
                "mode": "hmac-sha256" if self.auth.enabled else "none",
                "key_id": self.auth.key_id.hex() if self.auth.enabled else None,
            },
            "uptime_s": time.time() - self.started,
            "counters": {
                "observations": self.counters["observations"],
                "actions": n,
                "recoveries": self.counters["recoveries"],
                "queries": self.counters["queries"],
                "superseded": self.counters["superseded"],
                "dropped": dict(self.dropped),
                "dropped_total": sum(self.dropped.values()),
            },
            "inference_ms": {
                "mean": self.infer_ns_total / 1e6 / n if n else None,
                "max": self.infer_ns_max / 1e6 if n else None,
                **{
                    k: v
                    for k, v in self.inference_stats(INFO_WINDOW).items()
                    if k in ("p50", "p99")
                },
            },
        }

    def inference_stats(self, last: int | None = None) -> dict[str, Any]:
        """``n``, ``p50``, ``p99``, ``max`` (ms) of the policy's time per answer (the agent
        alone: not the message checks, which the action's ``t_send_ns - t_recv_ns`` also
        counts), over the ``last`` answers or all kept."""
        import numpy as np

        from deploy.ticklog import percentiles

        # A copy first (one step under the interpreter lock): an array that exports its buffer
        # cannot grow, and the serving thread appends to it meanwhile.
        kept = self.infer_ns[-last:] if last is not None else self.infer_ns[:]
        return percentiles(np.frombuffer(kept, np.int64) / 1e6)


def serve(
    checkpoint: str,
    *,
    endpoint: str = protocol.DEFAULT_ENDPOINT,
    prefix: str = protocol.DEFAULT_PREFIX,
    duration: float | None = None,
    stop: threading.Event | None = None,
    reload_s: float | None = 0.5,
    auth: protocol.MessageAuth | None = None,
    allow_remote: bool = False,
    realtime: str = "auto",
    task: str | None = None,
) -> dict[str, Any]:
    """Run the server until ``stop`` is set, SIGINT/SIGTERM, or ``duration`` seconds.

    ``reload_s``: checkpoint polling period for hot switching (None: no switching). ``auth``:
    the deployment's :class:`protocol.MessageAuth` (required; ``MessageAuth(None)`` is the
    insecure mode). ``realtime``: the serving thread under SCHED_FIFO ``SERVE_RT_PRIORITY``,
    as ``control --realtime`` does for its loop: ``auto`` where permitted, ``on`` (ValueError
    if not), ``off``. Raises ValueError, with no thread or Zenoh session left behind, when the
    endpoint is refused or busy or the checkpoint cannot be loaded."""
    import zenoh

    if auth is None:
        raise ValueError("serve needs the deployment key (auth=MessageAuth(credentials))")
    check_endpoint(endpoint, allow_remote=allow_remote)
    check_port_free(endpoint)
    stop = stop or threading.Event()
    conf = session_config(listen=[endpoint], prefix=prefix, allow_remote=allow_remote)
    try:
        session_cm = zenoh.open(conf)
    except zenoh.ZError as e:
        raise ValueError(f"cannot listen on {endpoint}: {str(e).splitlines()[0][:200]}") from None
    with session_cm as session, stop_on_signals(stop):
        # The checkpoint loads with the endpoint already held: no other process can take it
        # meanwhile, and a failing load still closes the session on the way out.
        server = PolicyServer(checkpoint, prefix=prefix, endpoint=endpoint, auth=auth, task=task)
        return _serve(server, session, stop, duration, reload_s, realtime)


def run_server(settings: ServeSettings, stop: threading.Event | None = None) -> dict[str, Any]:
    """``passive-rl serve``: check the endpoint and the prefix, load the deployment key (a
    warning on stderr without one), then `serve` the checkpoint. ValueError before anything
    starts for a refused endpoint or key."""
    from deploy.auth import warn_insecure

    settings.check_peer(settings.endpoint)
    auth = settings.message_auth()
    if not auth.enabled:
        warn_insecure(
            "observations and actions", "feed the policy observations and read or forge its actions"
        )
    return serve(
        settings.checkpoint,
        endpoint=settings.endpoint,
        prefix=settings.prefix,
        duration=settings.duration,
        stop=stop,
        reload_s=settings.reload_s or None,  # 0: no hot switching
        auth=auth,
        allow_remote=settings.allow_remote,
        task=settings.task,
    )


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


def _serve(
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

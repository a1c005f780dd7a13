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

Hot switching: a background thread polls the checkpoint directory (``reload_s``, default 0.5 s;
``save_checkpoint`` replaces it atomically). When ``meta.json`` names other weights (SHA-256),
the new agent is loaded and warmed up in that thread and swapped in by the serving loop between
two observations; actions then carry the new ``Agent.version``. A checkpoint that fails to load
is counted (``reload_errors``) and the old policy keeps serving.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any

from deploy import protocol
from deploy.transport import check_endpoint, check_port_free, session_config, stop_on_signals

#: Capacity of the observation subscriber's ring; Zenoh keeps the newest when it is full.
OBS_RING = 128
#: Payloads verified per pass at most (the pass then answers the newest valid one).
OBS_DRAIN = 64
#: Streams (control runs) whose last ``(episode, seq)`` is remembered for replay checks.
STREAM_MEMORY = 64


class PolicyServer:
    """Holds the agent and the counters; :meth:`handle` turns one payload into an action."""

    def __init__(
        self,
        checkpoint: str | os.PathLike[str],
        *,
        prefix: str = protocol.DEFAULT_PREFIX,
        endpoint: str = protocol.DEFAULT_ENDPOINT,
        auth: protocol.MessageAuth = protocol.NO_AUTH,
    ) -> None:
        import torch

        torch.set_num_threads(1)  # share the cores with the 1 kHz process
        self.checkpoint = str(Path(checkpoint).resolve())
        self.agent, self.meta = self._load()
        self._pending: tuple[Any, dict[str, Any]] | None = None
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
        self.infer_s_total = 0.0
        self.infer_s_max = 0.0

    def _load(self):
        import numpy as np

        from learner import CheckpointError, load_checkpoint

        agent, meta = load_checkpoint(self.checkpoint, device="cpu")
        # Any maze agent serves, whatever its critic sees; the wire carries 9 obs, 4 actions.
        dims = (agent.config.obs_dim, agent.config.act_dim)
        if dims != (protocol.OBS_DIM, protocol.ACT_DIM):
            raise CheckpointError(
                f"{self.checkpoint}: agent for obs_dim, act_dim = {dims}; the maze protocol "
                f"carries {protocol.OBS_DIM} observations and {protocol.ACT_DIM} actions"
            )
        # Warm up torch so the first real observation is not slow.
        agent.act(np.zeros(protocol.OBS_DIM, np.float32), deterministic=True)
        return agent, meta

    def _fingerprint(self) -> tuple[int, int, int]:
        st = os.stat(Path(self.checkpoint) / "meta.json")
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def watch(self, stop: threading.Event, period_s: float) -> None:
        """Poll the checkpoint; load changed weights for :meth:`swap` (runs in a thread)."""
        try:
            last = self._fingerprint()
        except OSError:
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
            current = (self._pending or (None, self.meta))[1]
            if meta.get("weights_sha256") == current.get("weights_sha256"):
                continue
            try:
                self._pending = self._load()
            except (ValueError, OSError, RuntimeError) as e:  # CheckpointError is a ValueError
                self.reload_errors += 1
                self.last_reload_error = str(e)

    def swap(self) -> bool:
        """Serve the agent the watcher loaded, if any (called between two observations)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return False
        self.agent, self.meta = pending
        self.reloads += 1
        return True

    @property
    def policy_version(self) -> int:
        return int(self.agent.version)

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
        t0 = time.perf_counter()
        try:
            action, info = self.agent.act(obs.obs, deterministic=True)
        except ValueError:  # the agent refuses e.g. a non-finite observation
            self.dropped["agent_refused"] += 1
            return None
        dt = time.perf_counter() - t0
        self.infer_s_total += dt
        self.infer_s_max = max(self.infer_s_max, dt)
        self.counters["actions"] += 1
        self.counters["recoveries"] += bool(info["recovery"])
        return protocol.encode_action(
            obs,
            action,
            t_recv_ns=t_recv,
            t_send_ns=time.monotonic_ns(),
            policy_version=self.policy_version,
            risk=info["risk"],
            recovery=info["recovery"],
            auth=self.auth,
        )

    def info(self) -> dict[str, Any]:
        n = self.counters["actions"]
        return {
            "protocol_version": protocol.PROTOCOL_VERSION,
            "checkpoint": self.checkpoint,
            "config": self.meta.get("config"),
            "checkpoint_counters": self.meta.get("counters"),
            "weights_sha256": self.meta.get("weights_sha256"),
            "policy_version": self.policy_version,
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
                "mean": 1e3 * self.infer_s_total / n if n else None,
                "max": 1e3 * self.infer_s_max if n else None,
            },
        }


def serve(
    checkpoint: str,
    *,
    endpoint: str = protocol.DEFAULT_ENDPOINT,
    prefix: str = protocol.DEFAULT_PREFIX,
    duration: float | None = None,
    stop: threading.Event | None = None,
    poll_s: float = 0.0005,
    reload_s: float | None = 0.5,
    auth: protocol.MessageAuth | None = None,
    allow_remote: bool = False,
) -> dict[str, Any]:
    """Run the server until ``stop`` is set, SIGINT/SIGTERM, or ``duration`` seconds.

    ``reload_s``: checkpoint polling period for hot switching (None: no switching). ``auth``:
    the deployment's :class:`protocol.MessageAuth` (required; ``MessageAuth(None)`` is the
    insecure mode). Raises ValueError, with no thread or Zenoh session left behind, when the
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
        server = PolicyServer(checkpoint, prefix=prefix, endpoint=endpoint, auth=auth)
        return _serve(server, session, stop, duration, poll_s, reload_s)


def _serve(
    server: PolicyServer,
    session,
    stop: threading.Event,
    duration: float | None,
    poll_s: float,
    reload_s: float | None,
) -> dict[str, Any]:
    import zenoh

    deadline = None if duration is None else time.monotonic() + duration
    keys = server.keys
    sub = session.declare_subscriber(keys["obs"], zenoh.handlers.RingChannel(OBS_RING))
    queryable = session.declare_queryable(keys["info"], zenoh.handlers.RingChannel(8))
    pub = session.declare_publisher(keys["action"])
    watcher = None
    if reload_s is not None:
        watcher = threading.Thread(
            target=server.watch, args=(stop, reload_s), daemon=True, name="checkpoint-watch"
        )
        watcher.start()
    try:
        print(
            json.dumps(
                {
                    "event": "ready",
                    "endpoint": server.endpoint,
                    "keys": keys,
                    "policy_version": server.policy_version,
                    "auth": server.info()["auth"],
                }
            ),
            flush=True,
        )
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            busy = False
            if server._pending is not None and server.swap():
                print(
                    json.dumps({"event": "reloaded", "policy_version": server.policy_version}),
                    flush=True,
                )
            newest, t_recv = None, 0
            for _ in range(OBS_DRAIN):
                sample = sub.try_recv()
                if sample is None:
                    break
                busy = True
                t = time.monotonic_ns()
                obs = server.accept(sample.payload)
                if obs is not None:
                    if newest is not None:
                        server.counters["superseded"] += 1
                    newest, t_recv = obs, t
            if newest is not None:
                out = server.answer(newest, t_recv)
                if out is not None:
                    pub.put(out)
            query = queryable.try_recv()
            if query is not None:
                busy = True
                server.counters["queries"] += 1
                with query:
                    query.reply(keys["info"], json.dumps(server.info()))
            if not busy:
                time.sleep(poll_s)
    finally:
        # No thread outlives the session: one left running into interpreter exit can abort it.
        stop.set()
        if watcher is not None:
            watcher.join(timeout=30)
    info = server.info()
    print(json.dumps({"event": "stopped", **info["counters"]}), flush=True)
    return info

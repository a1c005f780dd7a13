"""Policy server: observations in, actions of the whole agent out (``passive-rl serve``).

The agent acts as in deployment: ``Agent.act(obs, deterministic=True)`` -- the task policy's
mode, the safety critic's check and, above ``eps_risk``, the recovery policy. Each action
echoes the observation's ``seq``, ``t_obs_ns`` and ``episode`` and carries the policy version
(``deploy.protocol``). Only the newest observation is answered (``RingChannel(1)``): an older
one waiting behind it would only produce a stale action.

The server listens on its endpoint; the controller connects. An info query on
``PREFIX/policy/info`` answers JSON: checkpoint, config, policy version, counters.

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
from collections import Counter
from pathlib import Path
from typing import Any

from deploy import protocol
from deploy.transport import session_config, stop_on_signals


class PolicyServer:
    """Holds the agent and the counters; :meth:`handle` turns one payload into an action."""

    def __init__(self, checkpoint: str | os.PathLike[str], *, prefix: str = protocol.DEFAULT_PREFIX,
                 endpoint: str = protocol.DEFAULT_ENDPOINT) -> None:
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

    def handle(self, payload: bytes) -> bytes | None:
        """The action payload answering an observation payload, or None if it was dropped."""
        t_recv = time.monotonic_ns()
        self.counters["observations"] += 1
        try:
            obs = protocol.decode_observation(payload)
        except protocol.ProtocolError as e:
            self.dropped[e.reason] += 1
            return None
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
            obs, action, t_recv_ns=t_recv, t_send_ns=time.monotonic_ns(),
            policy_version=self.policy_version, risk=info["risk"], recovery=info["recovery"],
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
            "uptime_s": time.time() - self.started,
            "counters": {
                "observations": self.counters["observations"],
                "actions": n,
                "recoveries": self.counters["recoveries"],
                "queries": self.counters["queries"],
                "dropped": dict(self.dropped),
            },
            "inference_ms": {
                "mean": 1e3 * self.infer_s_total / n if n else None,
                "max": 1e3 * self.infer_s_max if n else None,
            },
        }


def serve(checkpoint: str, *, endpoint: str = protocol.DEFAULT_ENDPOINT,
          prefix: str = protocol.DEFAULT_PREFIX, duration: float | None = None,
          stop: threading.Event | None = None, poll_s: float = 0.0005,
          reload_s: float | None = 0.5) -> dict[str, Any]:
    """Run the server until ``stop`` is set, SIGINT/SIGTERM, or ``duration`` seconds.

    ``reload_s``: checkpoint polling period for hot switching (None: no switching)."""
    server = PolicyServer(checkpoint, prefix=prefix, endpoint=endpoint)
    stop = stop or threading.Event()
    with stop_on_signals(stop):
        return _serve(server, stop, duration, poll_s, reload_s)


def _serve(server: PolicyServer, stop: threading.Event, duration: float | None, poll_s: float,
           reload_s: float | None) -> dict[str, Any]:
    import zenoh

    endpoint = server.endpoint
    deadline = None if duration is None else time.monotonic() + duration
    keys = server.keys
    watcher = None
    if reload_s is not None:
        watcher = threading.Thread(target=server.watch, args=(stop, reload_s), daemon=True,
                                   name="checkpoint-watch")
        watcher.start()
    try:
        session_cm = zenoh.open(session_config(listen=[endpoint]))
    except zenoh.ZError as e:
        stop.set()
        raise ValueError(f"cannot listen on {endpoint}: {str(e).splitlines()[0][:200]}") from e
    with session_cm as session:
        sub = session.declare_subscriber(keys["obs"], zenoh.handlers.RingChannel(1))
        queryable = session.declare_queryable(keys["info"], zenoh.handlers.RingChannel(8))
        pub = session.declare_publisher(keys["action"])
        print(json.dumps({"event": "ready", "endpoint": endpoint, "keys": keys,
                          "policy_version": server.policy_version}), flush=True)
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            busy = False
            if server._pending is not None and server.swap():
                print(json.dumps({"event": "reloaded",
                                  "policy_version": server.policy_version}), flush=True)
            sample = sub.try_recv()
            if sample is not None:
                busy = True
                out = server.handle(sample.payload.to_bytes())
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
    stop.set()
    if watcher is not None:
        watcher.join(timeout=5)
    info = server.info()
    print(json.dumps({"event": "stopped", **info["counters"]}), flush=True)
    return info

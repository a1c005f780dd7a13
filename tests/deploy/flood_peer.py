"""An attacker's load for the deploy tests: ``python tests/deploy/flood_peer.py ENDPOINT KEY
SIZE SECONDS [MAGIC]`` puts junk on ``KEY`` through a session connected to ``ENDPOINT`` as
fast as Zenoh takes it, until ``SECONDS`` pass or SIGINT/SIGTERM."""

from __future__ import annotations

import json
import os
import sys
import threading
import time


def flood(
    endpoint: str, key_expr: str, size: int, duration: float, *, magic: bytes = b"PRLA"
) -> int:
    """Put junk on ``key_expr`` through a session connected to ``endpoint`` as fast as Zenoh
    takes it, for ``duration`` s: ``size``-byte payloads that start like a message of ``magic``
    (protocol version, then random bytes, so a receiver must check the MAC to tell). The load
    of an attacker, for the robustness tests; prints ``ready`` and ``done`` JSON events.
    Returns the number of puts."""
    import zenoh

    from deploy.protocol import PROTOCOL_VERSION
    from deploy.transport import session_config, stop_on_signals

    stop = threading.Event()
    head = magic + PROTOCOL_VERSION.to_bytes(2, "little")
    variants = [(head + os.urandom(max(0, size - len(head))))[:size] for _ in range(16)]
    sent = 0
    with stop_on_signals(stop), zenoh.open(session_config(connect=[endpoint])) as session:
        pub = session.declare_publisher(key_expr)
        # Wait until the session is up, so that the whole duration floods.
        end = time.monotonic() + 30
        while not list(session.info.peers_zid()) and time.monotonic() < end:
            time.sleep(0.05)
        print(json.dumps({"event": "ready", "endpoint": endpoint, "size": size}), flush=True)
        end = time.monotonic() + duration
        while not stop.is_set() and time.monotonic() < end:
            for payload in variants:
                pub.put(payload)
            sent += len(variants)
    print(json.dumps({"event": "done", "sent": sent}), flush=True)
    return sent


if __name__ == "__main__":
    endpoint, key, size, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    magic = (sys.argv[5] if len(sys.argv) > 5 else "PRLA").encode()
    flood(endpoint, key, size, seconds, magic=magic)

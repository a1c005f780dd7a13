"""Zenoh session configuration shared by ``serve`` and ``control`` (see ``deploy.protocol``).

Peers with multicast scouting off and explicit endpoints: the default listen address of Zenoh
binds every interface, so a session here always lists exactly what it listens on.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import threading
from collections.abc import Iterator

_ENDPOINT = re.compile(r"^tcp/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


def check_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` or raise ValueError."""
    m = _ENDPOINT.match(endpoint or "")
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(
            f"endpoint={endpoint!r} must look like tcp/127.0.0.1:7447 (tcp/HOST:PORT, port 1-65535)"
        )
    return endpoint


def session_config(*, listen: list[str] | None = None, connect: list[str] | None = None):
    """A ``zenoh.Config`` for a peer listening on / connecting to the given endpoints only."""
    import zenoh

    listen = [check_endpoint(e) for e in (listen or [])]
    connect = [check_endpoint(e) for e in (connect or [])]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` instead of raising (main thread only); restored on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda *_: stop.set())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

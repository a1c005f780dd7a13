"""Zenoh session configuration shared by ``serve`` and ``control`` (see ``deploy.protocol``).

Peers with multicast and gossip scouting off and explicit endpoints: the default listen address
of Zenoh binds every interface, so a session here always lists exactly what it listens on.
An endpoint off the loopback interface (``0.0.0.0``, ``[::]``, a host name or any address
outside 127.0.0.0/8 and ::1) is refused unless the caller passes ``allow_remote``.

Bounded input, enforced by Zenoh before a message reaches Python (:func:`session_config`):

* no shared memory transport (a peer on the same machine could otherwise hand over buffers of
  any size, past the size limits below);
* ``transport/link/rx/max_message_size`` = ``RX_MAX_MESSAGE``: a fragmented message that grows
  past it is dropped while it is reassembled;
* ``low_pass_filter`` (ingress): puts on ``PREFIX/obs`` and ``PREFIX/action`` above
  ``WIRE_SIZE_LIMIT`` bytes, and any message above ``RX_MAX_MESSAGE``, are dropped;
* ``downsampling`` (ingress, per remote session): at most ``RATE_LIMIT_HZ`` messages a second
  on each of ``PREFIX/obs``, ``PREFIX/action`` and the two info key expressions from any one
  peer; more are dropped by Zenoh (they are not counted by the receiver);
* ``transport/unicast/max_sessions`` = ``MAX_SESSIONS`` and a short ``accept_pending`` queue, so
  that the total rate of messages that can reach a receiver is bounded too.

The receivers (``deploy.controller``, ``deploy.server``) add their own checks on what passes.

:class:`PeerSettings` holds the options both peers take (key expression prefix, deployment
key, remote endpoints); the settings of each command derive from it.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import re
import signal
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

from deploy.protocol import DEFAULT_PREFIX, MessageAuth, keys, load_message_auth

_ENDPOINT = re.compile(r"^tcp/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")

#: Zenoh drops larger puts on the obs and action key expressions (the receivers count what is
#: above ``protocol.MAX_PAYLOAD`` and below this as ``oversized``).
WIRE_SIZE_LIMIT = 8192
#: Zenoh drops any larger message (info replies, the largest legitimate ones, are a few KiB).
RX_MAX_MESSAGE = 65536
#: Per remote session and key expression: twice the highest policy rate ``control`` accepts.
RATE_LIMIT_HZ = 2000.0
#: Remote sessions at once: the controller and the server need one each, plus monitors.
MAX_SESSIONS = 8


@dataclass(kw_only=True)
class PeerSettings:
    """What the policy server and the control process both take (``passive-rl serve`` and
    ``control``: each field's docstring is its ``--help`` line), keyword-only in the settings
    of each (`deploy.server.ServeSettings`, `deploy.controller.ControlSettings`)."""

    prefix: str = DEFAULT_PREFIX
    """key expression prefix"""
    key: str | None = field(default=None, metadata={"metavar": "FILE"})
    """the deployment key (from passive-rl deploy keygen; mode 0600): observations and actions
    are signed and checked with it (required)"""
    insecure_no_auth: bool = False
    """run without a key: messages are neither signed nor checked, so any peer that reaches the
    endpoints can drive the robot (experiments only)"""
    allow_remote: bool = False
    """allow endpoints off the loopback interface (0.0.0.0, [::], host names, other addresses);
    without it only 127.x.x.x, ::1 and localhost"""

    def message_auth(self) -> MessageAuth:
        """The signer/verifier of this run: the key of ``key``, or none with
        ``insecure_no_auth``; ValueError when neither (or both) is given."""
        return load_message_auth(self.key, self.insecure_no_auth, self.prefix)

    def check_peer(self, *endpoints: str | None) -> None:
        """ValueError unless every endpoint given is allowed (loopback only without
        ``allow_remote``) and the prefix makes valid key expressions."""
        for endpoint in endpoints:
            if endpoint is not None:
                check_endpoint(endpoint, allow_remote=self.allow_remote)
        keys(self.prefix)


def endpoint_host(endpoint: str) -> str:
    """The host part of a ``tcp/HOST:PORT`` endpoint (brackets of IPv6 removed)."""
    m = _ENDPOINT.match(endpoint or "")
    if not m:
        raise ValueError(f"endpoint={endpoint!r} must look like tcp/127.0.0.1:7447")
    return m.group(1).strip("[]")


def is_loopback(endpoint: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``; False for wildcards, names and the rest."""
    host = endpoint_host(endpoint)
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def check_endpoint(endpoint: str, *, allow_remote: bool = False) -> str:
    """``tcp/HOST:PORT`` on the loopback interface (any host with ``allow_remote``), or raise
    ValueError."""
    m = _ENDPOINT.match(endpoint or "")
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(
            f"endpoint={endpoint!r} must look like tcp/127.0.0.1:7447 (tcp/HOST:PORT, port 1-65535)"
        )
    host = m.group(1)
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"endpoint={endpoint!r}: {host} is not an IPv6 address") from None
    if not allow_remote and not is_loopback(endpoint):
        what = (
            "every interface"
            if host.strip("[]") in ("0.0.0.0", "::")
            else "an address off this machine's loopback interface"
        )
        raise ValueError(
            f"endpoint={endpoint!r} is {what}: peers on the network could reach it; pass "
            "--allow-remote to mean it (and give every process the deployment key, see "
            "deploy/README.md)"
        )
    return endpoint


def check_port_free(endpoint: str) -> None:
    """ValueError if ``endpoint``'s TCP port cannot be bound right now.

    Checked with a plain socket before Zenoh is asked to listen, so that the common mistake (a
    port in use) ends the process before any Zenoh runtime thread exists: a process that exits
    after a failed ``zenoh.open``, with Zenoh's runtime threads still being torn down, can abort
    (exit 134) instead of exiting with its error."""
    host = endpoint_host(endpoint)
    port = int(endpoint.rsplit(":", 1)[1])
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        infos = socket.getaddrinfo(host, port, family, socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise ValueError(f"cannot listen on {endpoint}: {e}") from None
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        # As Zenoh binds: SO_REUSEADDR, so a port in TIME_WAIT counts as free.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(infos[0][4])
        except OSError as e:
            raise ValueError(f"cannot listen on {endpoint}: {e.strerror}") from None


def session_config(
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    prefix: str = DEFAULT_PREFIX,
    allow_remote: bool = False,
):
    """A ``zenoh.Config`` for a peer listening on / connecting to the given endpoints only,
    with the input bounds of the module docstring on ``prefix``'s key expressions."""
    import zenoh

    listen = [check_endpoint(e, allow_remote=allow_remote) for e in (listen or [])]
    connect = [check_endpoint(e, allow_remote=allow_remote) for e in (connect or [])]
    k = keys(prefix)
    conf = zenoh.Config()

    def put(key: str, value) -> None:
        conf.insert_json5(key, json.dumps(value))

    put("mode", "peer")
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("listen/endpoints", listen)
    put("connect/endpoints", connect)
    put("transport/shared_memory/enabled", False)
    put("transport/link/rx/max_message_size", RX_MAX_MESSAGE)
    put("transport/unicast/max_sessions", MAX_SESSIONS)
    put("transport/unicast/accept_pending", MAX_SESSIONS)
    put("transport/unicast/accept_timeout", 2000)  # ms: a silent half-open link frees its slot
    put(
        "low_pass_filter",
        [
            {
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [k["obs"], k["action"]],
                "size_limit": WIRE_SIZE_LIMIT,
            },
            {
                "flows": ["ingress"],
                "messages": ["put", "delete", "query", "reply"],
                "key_exprs": ["**"],
                "size_limit": RX_MAX_MESSAGE,
            },
        ],
    )
    put(
        "downsampling",
        [
            {
                "flows": ["ingress"],
                "messages": ["put", "delete", "query"],
                "rules": [
                    {"key_expr": k[name], "freq": RATE_LIMIT_HZ}
                    for name in ("obs", "action", "info", "control_info")
                ],
            },
        ],
    )
    return conf


def publisher_qos() -> dict:
    """Keyword arguments of ``declare_publisher`` for observations and actions: express (sent at
    once rather than kept to share a batch) and real-time priority (ahead of info replies)."""
    import zenoh

    return {"express": True, "priority": zenoh.Priority.REAL_TIME}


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

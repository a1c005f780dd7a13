"""`ray_session()`: the one way every command starts or joins Ray.

* Ray already initialised in this process (a test, a notebook, a ``ray job``): used as it is
  and left running.
* ``RAY_ADDRESS`` set (other than ``local``): joins that cluster, and disconnects at the end.
* Otherwise: starts a local, single-machine Ray on this machine's cores (or ``num_cpus``)
  without the dashboard. Every port it opens is on the loopback address, and no process it
  started is left when the session ends, nor shortly after this process is killed.

Why the local Ray listens on loopback only
------------------------------------------
Ray's servers run whatever code they are sent, and the installed Ray (2.61) asks for no token
unless ``RAY_AUTH_MODE=token`` is set. Each of its listeners takes its address from one value,
the node's IP address (``--node-ip-address`` on every command line Ray builds). When that is a
loopback address, all of them bind 127.0.0.1 (or ::1): the GCS, the raylet (node manager and
object manager), the gRPC server of every worker and of the driver, the dashboard agent (gRPC,
HTTP on 52365, metrics exporter), the runtime-env agent and the monitor's and dashboard
process's metrics servers. For any other node address the C++ servers and the agent's gRPC
server bind every interface (``::``), the metrics servers every IPv4 interface, and the
runtime-env agent the node address. Upstream's change that binds the node address instead of
every interface (ray-project/ray #59852) is not in 2.61, and none of the system-config names
in its binaries sets a bind address; ``dashboard_host`` concerns only the dashboard's web
server, which is not started here.

``ray.init(_node_ip_address="127.0.0.1")`` is no way to get there on Linux: Ray replaces a
loopback address with the machine's own (``resolve_ip_for_localhost``) unless its local-only
mode is on, as it is by default on macOS and Windows. That mode is the environment variable
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read once when Ray is imported into
``ray._private.ray_constants.ENABLE_RAY_CLUSTER``. So the local session turns it on for the
``ray.init`` call: it sets the variable, which the processes Ray starts inherit, and the
constant, since Ray may have been imported already; both are restored once Ray is up. It then
checks that the node address is a loopback one and refuses to go on otherwise. No component
has to be switched off for this: all of them, the dashboard and runtime-env agents included,
work on loopback, and nothing is left listening on another address. The price is that no
other machine can join this local Ray; a cluster is joined through ``RAY_ADDRESS``.

Why nothing outlives the session
--------------------------------
A local session's processes are recognised in ``/proc``, whoever their parent is by then: they
carry an environment variable naming the session (``PASSIVE_RL_RAY_SESSION``, set for the
``ray.init`` call like the local-only switch), or they hold a file of the session's directory
(``/tmp/ray/session_...``, their logs) open for writing. The
second test is needed for the dashboard and runtime-env agents: renaming themselves
(``ray::DashboardAgent``) overwrites their copy of the environment. Files named after the
driver do not count, so a process merely forked from the driver is left alone.

On a normal exit the session calls ``ray.shutdown()`` and then ends whatever of them still
runs (SIGTERM, SIGKILL two seconds later). If this process dies without cleaning up
(``SIGKILL``, the OOM killer), Ray kills the GCS and the raylet itself (``PR_SET_PDEATHSIG``)
and the workers follow the raylet, but the agents notice the raylet is gone and then wait on
the dead GCS, still listening (over 40 s when measured, with no end in sight). So the session
starts a small watchdog process first (the standard library only, in its own process session
so that a Ctrl-C meant for the driver leaves it be): it holds a pipe from the driver, which
closes when the driver dies, and it notices being re-parented; it then ends every process of
the session, within about a second of the death. Only if the watchdog is killed as well can
the agents stay; a signal sent to the driver's process group does not reach it.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

#: The environment variable that marks every process of a local session: its value is the
#: session's token.
SESSION_ENV = "PASSIVE_RL_RAY_SESSION"
#: Ray's local-only switch (``"0"``: the node address is loopback); see the module docstring.
_LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: How long a marked process gets to exit after SIGTERM before it is sent SIGKILL.
_TERM_GRACE_S = 2.0


@dataclass(frozen=True)
class RaySession:
    """What `ray_session` opened: whether it started Ray, and the cluster's resources."""

    started: bool
    cpus: int
    gpus: int


@contextmanager
def ray_session(num_cpus: int | None = None) -> Iterator[RaySession]:
    """Use, join or start Ray for the body of the ``with`` block.

    An already initialised Ray is used and left running; ``RAY_ADDRESS`` joins that cluster;
    otherwise a local Ray with ``num_cpus`` CPUs (default: all of this machine's) is started
    on loopback only and torn down, all its processes with it, when the block ends.
    """
    import ray

    if ray.is_initialized():
        yield _describe(started=False)
        return
    address = os.environ.get("RAY_ADDRESS")
    if address and address != "local":  # "local": Ray's own word for a new local instance
        ray.init(address=address)
        try:
            yield _describe(started=True)
        finally:
            ray.shutdown()
        return
    with _local_ray(num_cpus or os.cpu_count() or 1):
        yield _describe(started=True)


def _session_dir() -> str | None:
    """This process's Ray session directory (``/tmp/ray/session_...``), if Ray tells."""
    import ray

    node = getattr(ray._private.worker, "_global_node", None)
    return node.get_session_dir_path() if node is not None else None


def _describe(started: bool) -> RaySession:
    import ray

    res = ray.cluster_resources()
    return RaySession(started, int(res.get("CPU", 0)), int(res.get("GPU", 0)))


@contextmanager
def _local_ray(num_cpus: int) -> Iterator[None]:
    """Start a loopback-only local Ray, and leave no process of it behind at the end."""
    import ray

    token = uuid.uuid4().hex
    session_dir: str | None = None
    # The watchdog starts first so that a kill during `ray.init` is covered too.
    watchdog = _start_watchdog(token)
    try:
        with _local_only_ray(), _scoped_env({SESSION_ENV: token}):
            # address="local": a new Ray even where this machine's /tmp/ray names a cluster
            # started by `ray start` (or left by one that died), which a bare init would join.
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False)
        try:
            session_dir = _session_dir()
            if session_dir:
                _tell_watchdog(watchdog, f"dir {session_dir}")
            node_ip = ray.util.get_node_ip_address()
            if not _is_loopback(node_ip):
                raise RuntimeError(
                    f"local Ray came up on {node_ip}, not on loopback: this Ray version does "
                    "not honour its local-only mode; refusing to run with open ports"
                )
            yield
        finally:
            ray.shutdown()
    finally:
        kill_session_processes(token, session_dir)
        _stop_watchdog(watchdog)


@contextmanager
def _local_only_ray() -> Iterator[None]:
    """Make Ray choose a loopback node address for an ``init`` within this block."""
    from ray._private import ray_constants

    # A Ray without this constant is caught by the loopback check after `ray.init`.
    saved = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    if saved is not None:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        with _scoped_env({_LOCAL_ONLY_ENV: "0"}):
            yield
    finally:
        if saved is not None:
            ray_constants.ENABLE_RAY_CLUSTER = saved


@contextmanager
def _scoped_env(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the processes started in the block, then restore them."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, old in saved.items():
            if old is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = old


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(addr, "ipv4_mapped", None)
    return (mapped or addr).is_loopback


def session_processes(
    token: str, session_dir: str | None = None, driver: int | None = None
) -> list[int]:
    """Pids of the running processes that belong to the local session ``token``.

    A process belongs to it if it carries the session's environment variable, or holds a file
    under ``session_dir`` open for writing (Ray's processes write their logs there; the agents
    need this, as renaming themselves overwrites their copy of the environment). Files named
    after the ``driver`` (default: this process), which a process forked from it would share,
    do not count, and neither does the driver itself. Reads ``/proc``; processes of other
    users and zombies are skipped.
    """
    driver = os.getpid() if driver is None else driver
    marker = f"{SESSION_ENV}={token}".encode()
    prefix = session_dir.rstrip("/") + "/" if session_dir else None
    skip = {os.getpid(), driver}
    try:
        entries = [int(e) for e in os.listdir("/proc") if e.isdigit()]
    except OSError:  # no /proc: nothing can be found, and nothing is claimed
        return []
    found = []
    for pid in entries:
        if pid in skip:
            continue
        if _has_marker(pid, marker) or (
            prefix is not None and _writes_under(pid, prefix, f"_{driver}.log")
        ):
            found.append(pid)
    return found


def _has_marker(pid: int, marker: bytes) -> bool:
    try:
        with open(f"/proc/{pid}/environ", "rb") as f:
            return marker in f.read().split(b"\0")
    except OSError:
        return False


def _writes_under(pid: int, prefix: str, foreign_suffix: str) -> bool:
    """Whether ``pid`` has a file under ``prefix`` open for writing (not ``*foreign_suffix``)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            path = os.readlink(f"/proc/{pid}/fd/{fd}")
            if not path.startswith(prefix) or path.endswith(foreign_suffix):
                continue
            with open(f"/proc/{pid}/fdinfo/{fd}") as f:
                flags = next(int(line.split()[1], 8) for line in f if line.startswith("flags:"))
        except (OSError, StopIteration, ValueError):
            continue
        if flags & (os.O_WRONLY | os.O_RDWR):
            return True
    return False


def _start_time(pid: int) -> str | None:
    """The start time of a running ``pid`` (tells a reused pid apart), None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            # The command name (field 2) may hold spaces; the fields after it do not.
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def kill_session_processes(
    token: str,
    session_dir: str | None = None,
    driver: int | None = None,
    grace_s: float = _TERM_GRACE_S,
) -> list[int]:
    """End every process of the session (see `session_processes`): SIGTERM, then SIGKILL.

    Those still running ``grace_s`` seconds after SIGTERM get SIGKILL, and so does any
    process of the session that started in the meantime. Returns the pids found at first.
    """
    started = {pid: _start_time(pid) for pid in session_processes(token, session_dir, driver)}
    started = {pid: t for pid, t in started.items() if t is not None}

    def running() -> list[int]:
        return [pid for pid, t in started.items() if _start_time(pid) == t]

    for pid in started:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while running() and time.monotonic() < deadline:
        time.sleep(0.05)
    late = set(running()) | set(session_processes(token, session_dir, driver))
    for pid in late:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return list(started)


def _start_watchdog(token: str) -> subprocess.Popen[bytes] | None:
    """Start the process that ends the session's processes if this one dies first."""
    if not os.path.isdir("/proc"):
        return None
    # `-I`: only the standard library is needed, and nothing from the environment or the
    # current directory should change what the watchdog runs. Its own session: a Ctrl-C or
    # hang-up sent to this process group must not take it down before it has cleaned up.
    # Nor does it carry the mark of a session this process itself belongs to (a local Ray
    # started from a worker of another): that session's clean-up must not end it first.
    env = {name: value for name, value in os.environ.items() if name != SESSION_ENV}
    return subprocess.Popen(
        [sys.executable, "-I", os.path.abspath(__file__), "watchdog", str(os.getpid()), token],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _tell_watchdog(watchdog: subprocess.Popen[bytes] | None, line: str) -> None:
    if watchdog is None or watchdog.stdin is None:
        return
    with contextlib.suppress(OSError):
        watchdog.stdin.write(line.encode() + b"\n")
        watchdog.stdin.flush()


def _stop_watchdog(watchdog: subprocess.Popen[bytes] | None) -> None:
    if watchdog is None:
        return
    # "done", then the pipe closes: the session has already been cleaned up.
    _tell_watchdog(watchdog, "done")
    with contextlib.suppress(OSError):
        if watchdog.stdin is not None:
            watchdog.stdin.close()
    try:
        watchdog.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        watchdog.kill()
        watchdog.wait()


def _watchdog(driver: int, token: str) -> None:
    """Wait for the session's driver to go, then end the session's processes.

    The driver holds the write end of this process's stdin, which closes when the driver exits
    or is killed; before that it sends ``dir <session dir>`` once Ray is up and ``done`` once
    it has cleaned up itself. Being re-parented also counts as the driver's death, in case a
    process forked from the driver still holds the pipe open.
    """
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_IGN)
    fd = sys.stdin.fileno()
    received = b""
    session_dir: str | None = None
    while os.getppid() == driver:
        ready, _, _ = select.select([fd], [], [], 0.25)
        if not ready:
            if session_dir is None:
                # Until the driver says, the GCS's command line tells where the session lives:
                # that covers a driver killed while `ray.init` is still starting the agents.
                session_dir = _session_dir_of(token)
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        received += chunk
        lines = received.decode(errors="replace").splitlines()
        if "done" in lines:
            return
        session_dir = next((ln[4:] for ln in lines if ln.startswith("dir ")), session_dir)
    kill_session_processes(token, session_dir or _session_dir_of(token), driver)


def _session_dir_of(token: str) -> str | None:
    """The ``--session-dir`` given to a running process of the session ``token``, if any."""
    for pid in session_processes(token):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                args = f.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        for arg in args:
            if arg.startswith("--session-dir="):
                return arg.split("=", 1)[1]
    return None


if __name__ == "__main__" and sys.argv[1:2] == ["watchdog"]:
    _watchdog(int(sys.argv[2]), sys.argv[3])

"""`ray_session()` starting a real local Ray: loopback-only ports, and no process left behind.

The processes of a session are found as Ray's own tools would see them, independently of how
the session marks them: descendants of the driver, and processes whose command line names the
session's directory. Their listening sockets are read through psutil (``/proc/net``).
"""

from __future__ import annotations

import ipaddress
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from training.session import SESSION_ENV, ray_session

# Real processes on real sessions: the end-to-end part of the suite.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
#: Ray opens some ports a while after `ray.init` returns: wait for these this long at most.
UP_S = 60.0
#: Processes that must be listening before the sockets are checked.
REQUIRED = ("gcs_server", "raylet", "ray::DashboardAgent", "ray::RuntimeEnvAgent")
#: Metrics servers on fixed ports (44217, 44227), which another Ray on the machine may hold:
#: waited for, a little, but not required.
OPTIONAL = ("monitor.py", "dashboard.py")
OPTIONAL_S = 5.0


def _is_loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip)
    mapped = getattr(addr, "ipv4_mapped", None)  # an IPv6 socket bound to ::ffff:127.0.0.1
    return (mapped or addr).is_loopback


def _alive(proc: psutil.Process) -> bool:
    try:
        return proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _role(proc: psutil.Process) -> str:
    """The process name, or for a Python process the script it runs (``monitor.py``)."""
    name = proc.name()
    if not name.startswith("python"):
        return name
    scripts = [Path(arg).name for arg in proc.cmdline()[1:] if arg.endswith(".py")]
    return scripts[0] if scripts else name


def _listening(procs: list[psutil.Process]) -> list[tuple[str, int, int, str]]:
    """(ip, port, pid, role) of every listening TCP socket of ``procs``."""
    found = []
    for proc in procs:
        try:
            role = _role(proc)
            conns = proc.net_connections(kind="tcp")
        except psutil.Error:
            continue
        found += [
            (c.laddr.ip, c.laddr.port, proc.pid, role)
            for c in conns
            if c.status == psutil.CONN_LISTEN
        ]
    return found


def _session_processes(root: psutil.Process, session_dir: str | None) -> list[psutil.Process]:
    """The descendants of ``root``, and any process whose command line names ``session_dir``."""
    procs = {p.pid: p for p in root.children(recursive=True)}
    if session_dir:
        for p in psutil.process_iter(["cmdline"]):
            if session_dir in " ".join(p.info["cmdline"] or []):
                procs.setdefault(p.pid, p)
    procs.pop(os.getpid(), None)
    return list(procs.values())


def _wait_until_up(root: psutil.Process, session_dir: str | None) -> list[psutil.Process]:
    """The session's processes once the `REQUIRED` ones (and, briefly, `OPTIONAL`) listen."""
    deadline = time.monotonic() + UP_S
    required_up_at = None
    while True:
        procs = _session_processes(root, session_dir)
        up = {role for _, _, _, role in _listening(procs)}
        now = time.monotonic()
        if set(REQUIRED) <= up:
            required_up_at = required_up_at or now
            if set(OPTIONAL) <= up or now > required_up_at + OPTIONAL_S:
                return procs
        elif now > deadline:
            pytest.fail(f"Ray never came up; listening: {sorted(up)}")
        time.sleep(0.5)


@pytest.fixture
def fresh_ray(monkeypatch):
    """No Ray in this process and no cluster address: `ray_session` starts its own."""
    import ray

    if ray.is_initialized():
        pytest.skip("Ray is already initialised in this process; ray_session would reuse it")
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of its own
    return ray


def test_a_local_session_listens_on_loopback_only_and_leaves_no_process(fresh_ray):
    ray = fresh_ray
    me = psutil.Process()
    before = {(ip, port) for ip, port, _, _ in _listening([me])}
    local_only_before = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    cluster_mode_before = ray._private.ray_constants.ENABLE_RAY_CLUSTER

    with ray_session(num_cpus=2) as session:
        assert session.started and session.cpus == 2

        @ray.remote
        def size(data: bytes) -> int:
            return len(data)

        @ray.remote
        class Counter:
            def __init__(self) -> None:
                self.n = 0

            def add(self, k: int) -> int:
                self.n += k
                return self.n

        # A task, an actor and an object too big to be inlined: every server gets used.
        big = ray.put(b"x" * 1_000_000)
        assert ray.get(size.remote(big)) == 1_000_000
        assert ray.get(Counter.remote().add.remote(3)) == 3

        session_dir = ray._private.worker._global_node.get_session_dir_path()
        procs = _wait_until_up(me, session_dir)
        mine = [s for s in _listening([me]) if (s[0], s[1]) not in before]
        sockets = _listening(procs) + mine
        exposed = [s for s in sockets if not _is_loopback(s[0])]
        assert not exposed, f"listening beyond loopback: {exposed}"
        # The settings that put Ray on loopback were for its processes only.
        assert os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") == local_only_before
        assert SESSION_ENV not in os.environ
        assert ray._private.ray_constants.ENABLE_RAY_CLUSTER is cluster_mode_before
        procs = _session_processes(me, session_dir)

    assert not ray.is_initialized()
    left = [(p.pid, p.name()) for p in procs if _alive(p)]
    assert not left, f"left running after the session: {left}"


def _read_line(proc: subprocess.Popen[str], timeout: float) -> str:
    """The next line ``proc`` prints, or "" if it prints none within ``timeout`` seconds."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    return proc.stdout.readline() if ready else ""


CHILD = textwrap.dedent(
    """
    import time

    import ray

    from training.session import ray_session

    with ray_session(num_cpus=1):
        assert ray.get(ray.remote(lambda: 1).remote()) == 1
        print("session", ray._private.worker._global_node.get_session_dir_path(), flush=True)
        time.sleep(600)
    """
)


def test_a_killed_driver_leaves_no_ray_process_behind(fresh_ray):
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True
    )
    procs: list[psutil.Process] = []
    try:
        line = _read_line(child, timeout=120.0)
        assert line.startswith("session "), f"the child did not start Ray: {line!r}"
        procs = _wait_until_up(psutil.Process(child.pid), line.split(maxsplit=1)[1].strip())
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)

        deadline = time.monotonic() + 20.0
        while any(_alive(p) for p in procs) and time.monotonic() < deadline:
            time.sleep(0.25)
        listening = _listening([p for p in procs if _alive(p)])
        assert not listening, f"still listening after the driver was killed: {listening}"
        left = [(p.pid, p.name()) for p in procs if _alive(p)]
        assert not left, f"still running after the driver was killed: {left}"
    finally:
        child.kill()
        child.wait()
        for p in procs:  # a failed run must not leave its Ray behind for the next test
            if _alive(p):
                p.kill()

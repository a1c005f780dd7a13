"""Python subprocesses for the multi-process commands and their tests (deploy bench, deploy
tests): each in its own process group, stdout/stderr to files, stopped cleanly or killed."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


# Ray gives its workers ports 10002-19999 by default; ports from 20000 up to the kernel's
# ephemeral range are taken only by a process that asks for that very port.
_FIRST_PORT = 20000


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now, for a process to listen on.

    Drawn at random between Ray's worker ports and the kernel's ephemeral range: a port the
    kernel hands out for a bind to port 0 or for an outgoing connection (as Ray, Zenoh and every
    client on the machine do all the time) could be taken again before the caller's process
    binds it; a port below that range is taken only by another process that draws the same one.
    """
    low = _ephemeral_low()
    rng = random.SystemRandom()
    if low - _FIRST_PORT >= 1000:
        for _ in range(100):
            port = rng.randrange(_FIRST_PORT, low)
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    continue
                return port
    with socket.socket() as s:  # an unusual port range: whatever the kernel gives
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PythonProcess:
    """``python ARGS`` from the repository root, in its own session, output to
    ``OUT_DIR/NAME.out`` and ``.err``."""

    def __init__(self, args: list[str], out_dir: Path, name: str) -> None:
        self.out, self.err = Path(out_dir) / f"{name}.out", Path(out_dir) / f"{name}.err"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        with open(self.out, "wb") as o, open(self.err, "wb") as e:
            self.p = subprocess.Popen(
                [sys.executable, *args],
                cwd=REPO,
                stdout=o,
                stderr=e,
                env=env,
                start_new_session=True,
            )

    def text(self) -> str:
        """The tails of stdout and stderr (for error messages)."""
        return self.out.read_text()[-4000:] + "\n--- stderr ---\n" + self.err.read_text()[-4000:]

    def wait_for(self, needle: str, timeout: float) -> None:
        """Until `needle` appears in stdout; RuntimeError if the process ends or time runs out."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if needle in self.out.read_text():
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"{needle!r} not seen (rc={self.p.poll()}):\n{self.text()}")

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout=timeout)

    def stop(self, timeout: float = 20.0) -> None:
        """SIGINT (a clean stop), then SIGKILL of the group if it does not end."""
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()

    def kill(self) -> None:
        """SIGKILL of the whole process group."""
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(timeout=10)

"""Helpers of the deploy tests: free ports, an untrained checkpoint, bounded subprocesses."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli_module() -> str:
    """``services.cli`` once it lists the deploy commands, else the module's own entry."""
    from services import cli

    return "services.cli" if "services.deploy_cli" in cli.COMMAND_MODULES else "services.deploy_cli"


class Proc:
    """A subprocess with stdout/stderr in files; killed (with its group) on close."""

    def __init__(self, args: list[str], out_dir: Path, name: str) -> None:
        self.out = out_dir / f"{name}.out"
        self.err = out_dir / f"{name}.err"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        with open(self.out, "wb") as o, open(self.err, "wb") as e:
            self.p = subprocess.Popen([sys.executable, "-m", cli_module(), *args], cwd=REPO,
                                      stdout=o, stderr=e, start_new_session=True)

    def text(self) -> str:
        return self.out.read_text() + "\n--- stderr ---\n" + self.err.read_text()[-4000:]

    def wait_for(self, needle: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if needle in self.out.read_text():
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{needle!r} not seen (rc={self.p.poll()}):\n{self.text()}")

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout=timeout)

    def kill(self) -> None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(timeout=10)


@pytest.fixture
def procs():
    """Start processes with ``procs(args, out_dir, name)``; all are killed at the end."""
    started: list[Proc] = []

    def start(args: list[str], out_dir: Path, name: str) -> Proc:
        proc = Proc(args, out_dir, name)
        started.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in started:
            proc.kill()


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained maze agent saved with save_checkpoint."""
    from learner import Agent, save_checkpoint
    from services.agents import env_spaces_meta, maze_agent_config

    path = tmp_path_factory.mktemp("deploy_ckpt") / "ckpt"
    save_checkpoint(path, Agent(maze_agent_config()), env_spaces_meta())
    return path


def read_summary(path: Path, proc: Proc) -> dict:
    assert path.is_file(), f"no summary written:\n{proc.text()}"
    return json.loads(path.read_text())


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def port2(port) -> int:
    """A second free port, different from ``port``."""
    while (other := free_port()) == port:
        pass
    return other


@pytest.fixture
def summary_of():
    return read_summary

"""Helpers of the deploy tests: free ports, an untrained checkpoint, a deployment key, bounded
subprocesses and the command lines they run."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest

from deploy.subprocesses import PythonProcess, free_port


def cli_module() -> str:
    """``services.cli`` once it lists the deploy commands, else the module's own entry."""
    from services import cli

    return "services.cli" if "services.deploy_cli" in cli.COMMAND_MODULES else "services.deploy_cli"


class Proc(PythonProcess):
    """``python -m services.cli ARGS`` (``python ARGS`` with ``raw``; see
    deploy.subprocesses); waits raise AssertionError."""

    def __init__(self, args: list[str], out_dir: Path, name: str, raw: bool = False) -> None:
        super().__init__(args if raw else ["-m", cli_module(), *args], out_dir, name)

    def wait_for(self, needle: str, timeout: float) -> None:
        try:
            super().wait_for(needle, timeout)
        except RuntimeError as e:
            raise AssertionError(str(e)) from None


def control_args(
    endpoint: str,
    *,
    summary: Path | None = None,
    duration: float | None = None,
    max_action_age_ms: float | None = None,
    listen: str | None = None,
    layer: str | None = None,
    key: Path | None = None,
    insecure: bool = False,
    extra: Sequence[str] = (),
) -> list[str]:
    """The arguments of ``passive-rl control`` (for ``procs``): each option given, then `extra`,
    then ``--key KEY`` or ``--insecure-no-auth``."""
    opts = {
        "--layer": layer,
        "--endpoint": endpoint,
        "--listen": listen,
        "--duration": duration,
        "--max-action-age-ms": max_action_age_ms,
        "--summary": summary,
    }
    tail = ["--insecure-no-auth"] if insecure else []
    return ["control", *_options(opts), *extra, *_options({"--key": key}), *tail]


def serve_args(
    endpoint: str, *, checkpoint: Path, reload_s: float | None = None, key: Path | None = None
) -> list[str]:
    """The arguments of ``passive-rl serve`` (for ``procs``)."""
    opts = {
        "--checkpoint": checkpoint,
        "--endpoint": endpoint,
        "--reload-s": reload_s,
        "--key": key,
    }
    return ["serve", *_options(opts)]


def _options(opts: dict[str, object]) -> list[str]:
    """``NAME VALUE`` for each option with a value (None: left out)."""
    return [a for name, v in opts.items() if v is not None for a in (name, str(v))]


@pytest.fixture
def procs():
    """Start processes with ``procs(args, out_dir, name)`` (``raw=True``: ``python ARGS``
    rather than a ``passive-rl`` command); all are killed at the end."""
    started: list[Proc] = []

    def start(args: list[str], out_dir: Path, name: str, raw: bool = False) -> Proc:
        proc = Proc(args, out_dir, name, raw)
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
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    path = tmp_path_factory.mktemp("deploy_ckpt") / "ckpt"
    save_checkpoint(path, Agent(maze_agent_config()), env_spaces_meta())
    return path


@pytest.fixture(scope="session")
def deploy_key(tmp_path_factory) -> Path:
    """A deployment key file made by ``passive-rl deploy keygen`` (mode 0600)."""
    import subprocess
    import sys

    from deploy.subprocesses import REPO

    path = tmp_path_factory.mktemp("deploy_key") / "deploy.key"
    res = subprocess.run(
        [sys.executable, "-m", cli_module(), "deploy", "keygen", "--out", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    return path


@pytest.fixture(scope="session")
def auth(deploy_key):
    """The :class:`deploy.protocol.MessageAuth` of ``deploy_key`` (default prefix)."""
    from deploy.auth import load_key
    from deploy.protocol import MessageAuth

    return MessageAuth(load_key(deploy_key))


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


@pytest.fixture(name="control_args")
def control_args_fixture():
    """:func:`control_args` (test modules do not import the conftest)."""
    return control_args


@pytest.fixture(name="serve_args")
def serve_args_fixture():
    """:func:`serve_args`."""
    return serve_args


class Monitor:
    """A Zenoh session that only queries (live counters, the server's info), opened again when
    it has had no reply for `REOPEN_S` seconds: a link made while the process it connects to
    is still starting up can be dropped by that process (its accept timeout, under load) and a
    peer does not always make it again, so a test would wait on a dead link until its bound."""

    REOPEN_S = 10.0

    def __init__(self, connect: list[str]) -> None:
        from deploy.transport import session_config

        self._config = lambda: session_config(connect=connect)
        self._open()

    def _open(self) -> None:
        import time

        import zenoh

        self.session = zenoh.open(self._config())
        self.last_reply = time.monotonic()

    def get(self, key: str, timeout: float = 1.0) -> list:
        """The replies to a query of `key` (a list, as many as came within `timeout`)."""
        import time

        replies = list(self.session.get(key, timeout=timeout))
        now = time.monotonic()
        if any(r.ok is not None for r in replies):
            self.last_reply = now
        elif now - self.last_reply > self.REOPEN_S:
            self.session.close()
            self._open()
        return replies

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture
def monitor():
    """``monitor(endpoints)``: a `Monitor` connected to them (use it in a ``with``)."""
    return Monitor

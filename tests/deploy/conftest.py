"""Helpers of the deploy tests: free ports, an untrained checkpoint, bounded subprocesses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.subprocesses import PythonProcess, free_port


def cli_module() -> str:
    """``services.cli`` once it lists the deploy commands, else the module's own entry."""
    from services import cli

    return "services.cli" if "services.deploy_cli" in cli.COMMAND_MODULES else "services.deploy_cli"


class Proc(PythonProcess):
    """``python -m services.cli ARGS`` (see services.subprocesses); waits raise AssertionError."""

    def __init__(self, args: list[str], out_dir: Path, name: str) -> None:
        super().__init__(["-m", cli_module(), *args], out_dir, name)

    def wait_for(self, needle: str, timeout: float) -> None:
        try:
            super().wait_for(needle, timeout)
        except RuntimeError as e:
            raise AssertionError(str(e)) from None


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
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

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

"""docker-compose.yml, Dockerfile and .dockerignore, checked without a Docker engine.

Every service command is a real invocation: ``passive-rl`` commands answer ``--help`` (run as
``python -m services.cli <sub> --help``) and their full argument lists parse; ``ray`` and
``rerun`` commands use options their ``--help`` lists. Every published port binds 127.0.0.1.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
REQUIRED = ("ray-head", "ray-worker", "training", "policy-server", "controller", "rerun-viewer")
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


@pytest.fixture(scope="module")
def services() -> dict:
    data = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    assert isinstance(data, dict) and isinstance(data.get("services"), dict)
    return data["services"]


def _command(svc: dict) -> list[str]:
    """The service's command as a list, ${VAR:-default} replaced by its default."""
    cmd = svc["command"]
    assert isinstance(cmd, list), "commands are exec-form lists (no shell)"
    return [_VAR.sub(lambda m: m.group(2) or "", str(a)) for a in cmd]


def _env(svc: dict) -> dict:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(e.split("=", 1) for e in env)
    return env


def test_services_present(services):
    for name in REQUIRED:
        assert name in services, name
    assert services["zenoh-router"]["profiles"] == ["zenoh"]
    worker = services["ray-worker"]
    assert "container_name" not in worker and "ports" not in worker  # --scale works
    for svc in services.values():
        assert svc.get("network_mode") != "host"


def test_published_ports_bind_loopback_only(services):
    published = {}
    for name, svc in services.items():
        for port in svc.get("ports", []):
            if isinstance(port, dict):  # long syntax
                assert port.get("host_ip") == "127.0.0.1", (name, port)
                published[int(port["published"])] = name
            else:
                port = str(port)
                assert port.startswith("127.0.0.1:") and port.count(":") == 2, (name, port)
                published[int(port.split(":")[1])] = name
    assert published[8265] == "ray-head"  # dashboard / Jobs API
    assert published[10001] == "ray-head"  # Ray Client
    assert published[9090] == "rerun-viewer"
    assert "ports" not in services["policy-server"]  # the compose network only


def _passive_rl_command(svc: dict) -> list[str] | None:
    """The ``passive-rl ...`` a service runs: its command, or what it submits as a Ray job
    (``ray job submit ... -- passive-rl ...``); None for other commands."""
    cmd = _command(svc)
    if cmd[:3] == ["ray", "job", "submit"] and "--" in cmd:
        cmd = cmd[cmd.index("--") + 1 :]
    return cmd if cmd[0] == "passive-rl" else None


def _passive_rl_services(services) -> list[str]:
    return [n for n, s in services.items() if "command" in s and _passive_rl_command(s)]


def test_passive_rl_commands_answer_help_and_parse(services):
    from services import cli

    names = _passive_rl_services(services)
    subs = {n: _passive_rl_command(services[n])[1] for n in names}
    expected = {"training": "train", "policy-server": "serve", "controller": "control"}
    assert expected.items() <= subs.items()
    parser = cli.build_parser()
    for name in names:
        cmd = _passive_rl_command(services[name])
        sub = cmd[1]
        res = subprocess.run(
            [sys.executable, "-m", "services.cli", sub, "--help"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 0, (name, res.stderr)
        assert f"usage: passive-rl {sub}" in res.stdout
        args = parser.parse_args(cmd[1:])  # every option of the service exists
        assert args.command == sub


def test_service_wiring(services):
    from services import cli

    parser = cli.build_parser()
    training = _command(services["training"])
    # A Ray job through the head's Jobs API (not Ray Client), of a config that learns.
    assert training[: training.index("--")] == [
        "ray", "job", "submit", "--address", "http://ray-head:8265"
    ]  # fmt: skip
    train = parser.parse_args(_passive_rl_command(services["training"])[1:])
    assert train.config == "eb8"
    assert "RAY_ADDRESS" not in _env(services["training"])  # the job supervisor sets it
    serve = parser.parse_args(_command(services["policy-server"])[1:])
    control = parser.parse_args(_command(services["controller"])[1:])
    assert serve.checkpoint == f"{train.out}/checkpoint"
    port = serve.endpoint.rsplit(":", 1)[1]
    assert serve.endpoint == f"tcp/0.0.0.0:{port}"
    assert control.endpoint == f"tcp/policy-server:{port}"  # by service name
    assert control.layer == "on"
    # Both sign and check with the deployment key, a compose secret; the network is remote.
    compose = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    secret = compose["secrets"]["deploy_key"]["file"]
    assert _VAR.sub(lambda m: m.group(2) or "", secret) == "./runs/deploy.key"  # ignored by git
    assert "runs" in (ROOT / ".dockerignore").read_text(encoding="utf-8").split()  # and images
    for name, args in (("policy-server", serve), ("controller", control)):
        assert services[name]["secrets"] == ["deploy_key"], name
        assert args.key == "/run/secrets/deploy_key" and not args.insecure_no_auth, name
        assert args.allow_remote, name  # 0.0.0.0 / a service name: refused without it
    # serve waits for the checkpoint by restarting, not by re-running training
    assert services["policy-server"]["restart"] == "on-failure"
    assert "training" not in services["policy-server"].get("depends_on", {})


def _help_options(cmd: list[str]) -> set[str]:
    exe = shutil.which(cmd[0])
    if exe is None:
        pytest.skip(f"{cmd[0]} is not installed here")
    sub = cmd[1:3] if cmd[1:2] == ["job"] else cmd[1:2]
    helpcmd = [exe, *sub, "--help"] if cmd[0] == "ray" else [exe, "--help"]
    res = subprocess.run(helpcmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return set(re.findall(r"--[a-z][a-z0-9-]*", res.stdout))


def test_ray_and_rerun_commands_use_real_options(services):
    for name, svc in services.items():
        if "command" not in svc or name == "zenoh-router":
            continue
        cmd = _command(svc)
        if cmd[0] == "passive-rl":
            continue
        assert cmd[0] in ("ray", "rerun"), (name, cmd)
        if cmd[0] == "ray":
            assert cmd[1] in ("start", "job"), (name, cmd)
        if "--" in cmd:
            cmd = cmd[: cmd.index("--")]  # what follows is the job's own command line
        known = _help_options(cmd)
        used = {a.split("=", 1)[0] for a in cmd if a.startswith("--")}
        assert used <= known, (name, used - known)
    head = _command(services["ray-head"])
    assert "--head" in head and "--dashboard-host=0.0.0.0" in head  # published on loopback
    assert "--address=ray-head:6379" in _command(services["ray-worker"])


def test_dockerfile_installs_the_project():
    text = DOCKERFILE.read_text(encoding="utf-8")
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    code = "\n".join(lines)  # without comments
    assert lines[0].startswith("FROM python:3.1")
    assert re.search(r"pip install (--no-deps )?(-e )?\.(\s|$)", code), "installs the project"
    torch_line = next(ln for ln in lines if "torch>=" in ln)
    assert '"torch>=2.4,<2.14"' in torch_line
    assert "--index-url https://download.pytorch.org/whl/cpu" in torch_line
    assert "COPY . /app" in lines
    assert code.index("whl/cpu") < code.index("pip install --no-deps -e .")  # no CUDA pull
    # The dependencies are installed from pyproject.toml alone, before the source is copied,
    # so a source edit does not reinstall them; the project install then adds nothing.
    assert "COPY pyproject.toml /app/" in lines
    assert code.index("pip install -r /tmp/requirements.txt") < code.index("COPY . /app")
    ignore = (ROOT / ".dockerignore").read_text(encoding="utf-8").split()
    assert ".git" in ignore and "runs" in ignore

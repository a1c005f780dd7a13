"""The deploy commands as real processes refuse what they should, early, with one clear line
and exit code 2: keys (made, kept, required), busy ports, endpoints off the loopback interface,
an unwritable ``--summary``; and a failing run still writes its summary."""

from __future__ import annotations

import json
import socket

import pytest

# Real processes on real sessions: the end-to-end part of the suite.
pytestmark = pytest.mark.slow

START_TIMEOUT = 180  # s: imports; on a 2-core machine loaded eight times over, 90 s and more


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _refused(proc, *needles: str, timeout: float = START_TIMEOUT) -> str:
    """Wait for exit code 2 and one error line holding every needle, no traceback."""
    rc = proc.wait(timeout)
    err = proc.err.read_text()
    assert rc == 2, proc.text()
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert lines and all(n in lines[-1] for n in needles), (needles, err)
    return err


def test_keygen_makes_a_private_key_and_never_overwrites_it(tmp_path, procs):
    key = tmp_path / "deploy.key"
    gen = procs(["deploy", "keygen", "--out", str(key)], tmp_path, "keygen")
    assert gen.wait(START_TIMEOUT) == 0, gen.text()
    assert key.stat().st_mode & 0o777 == 0o600
    text = key.read_text()
    assert len(bytes.fromhex(text.strip())) == 32
    assert "key id" in gen.out.read_text() and text.strip() not in gen.out.read_text()
    again = procs(["deploy", "keygen", "--out", str(key)], tmp_path, "keygen2")
    _refused(again, "refusing to overwrite")
    assert key.read_text() == text


def test_serve_and_control_require_a_private_key(
    tmp_path, procs, serve_args, control_args, port, deploy_key
):
    missing = procs(control_args(_ep(port), duration=30), tmp_path, "nokey")
    _refused(missing, "--key FILE is required", "keygen", "--insecure-no-auth")
    shared = tmp_path / "shared.key"
    shared.write_bytes(deploy_key.read_bytes())
    shared.chmod(0o644)
    for name, args in (
        ("serve", serve_args(_ep(port), checkpoint=tmp_path / "none", key=shared)),
        ("control", control_args(_ep(port), key=shared)),
    ):
        _refused(procs(args, tmp_path, f"{name}-open-key"), "group or others", "chmod 600")


def test_serve_on_a_busy_port_exits_2_before_loading_anything(
    tmp_path, procs, serve_args, deploy_key
):
    """The port is checked before Zenoh is started and before the checkpoint is read (here it
    does not even exist), so the process ends at once and cleanly, every time."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for i in range(4):
            args = serve_args(_ep(port), checkpoint=tmp_path / "not-there", key=deploy_key)
            proc = procs(args, tmp_path, f"serve{i}")
            _refused(proc, f"cannot listen on {_ep(port)}", "in use")
            assert "ready" not in proc.out.read_text()


def test_endpoints_off_loopback_need_allow_remote(
    tmp_path, procs, serve_args, control_args, port, deploy_key
):
    none = tmp_path / "none"
    cases = {
        "serve-any4": serve_args(f"tcp/0.0.0.0:{port}", checkpoint=none, key=deploy_key),
        "serve-any6": serve_args(f"tcp/[::]:{port}", checkpoint=none, key=deploy_key),
        "serve-lan": serve_args(f"tcp/192.168.7.7:{port}", checkpoint=none, key=deploy_key),
        "control-host": control_args(f"tcp/policy-server:{port}", key=deploy_key),
        "control-listen": control_args(_ep(port), listen=f"tcp/0.0.0.0:{port}", key=deploy_key),
    }
    for name, args in cases.items():
        _refused(procs(args, tmp_path, name), "--allow-remote")


def test_control_refuses_an_unwritable_summary_before_running(
    tmp_path, procs, control_args, port, deploy_key
):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    for option in ("--summary", "--timing"):
        args = control_args(
            _ep(port), duration=120, extra=[option, str(blocker / "out")], key=deploy_key
        )
        proc = procs(args, tmp_path, f"control{option}")
        _refused(proc, option, "not writable", timeout=60)  # not after a 120 s run
        assert '"ticks"' not in proc.out.read_text()  # it never ran


def test_a_failing_run_still_writes_its_summary(tmp_path, procs, control_args, port, deploy_key):
    summary = tmp_path / "summary.json"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        args = control_args(
            _ep(port), listen=_ep(taken), duration=60, summary=summary, key=deploy_key
        )
        proc = procs(args, tmp_path, "control")
        _refused(proc, f"cannot listen on {_ep(taken)}")
    s = json.loads(summary.read_text())
    assert s["exit"] == "error" and "cannot listen" in s["error"] and s["ticks"] == 0
    assert s["auth"]["mode"] == "hmac-sha256"
    # The same counters are the last stdout line.
    assert json.loads(proc.out.read_text().splitlines()[-1])["exit"] == "error"

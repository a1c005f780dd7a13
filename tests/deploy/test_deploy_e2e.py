"""``serve`` and ``control`` as real processes over real Zenoh sessions on 127.0.0.1.

Assertions are about behaviour (actions applied, holds, drops), never about timing.
"""

from __future__ import annotations

import json
import shutil
import signal
import struct
import time

import numpy as np
import pytest
import zenoh

from deploy import protocol as P
from deploy.recording import read_entities, read_scalars
from deploy.transport import session_config

# Real processes on real sessions: the end-to-end part of the suite.
pytestmark = pytest.mark.slow

KEYS = P.keys(P.DEFAULT_PREFIX)
# s: torch + MuJoCo imports; on a 2-core machine loaded eight times over they took 90 s and more.
START_TIMEOUT = 180
# s: a bound on "never happened", start-up of a process included (imports take most of
# START_TIMEOUT on a loaded 2-core machine); never a speed goal.
RUN_TIMEOUT = 300


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _query(session, key: str, timeout: float = 1.0) -> dict | None:
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def _server_info(session, timeout: float = 2.0) -> dict | None:
    return _query(session, KEYS["info"], timeout)


def test_serve_and_control_end_to_end(
    tmp_path,
    procs,
    serve_args,
    control_args,
    port,
    port2,
    checkpoint,
    summary_of,
    deploy_key,
    auth,
    monitor,
):
    args = serve_args(_ep(port), checkpoint=checkpoint, key=deploy_key)
    server = procs(args, tmp_path, "serve")
    server.wait_for('"event": "ready"', START_TIMEOUT)
    rrd, summary = tmp_path / "run.rrd", tmp_path / "summary.json"
    args = control_args(
        _ep(port),
        listen=_ep(port2),
        duration=600,
        layer="on",
        extra=["--rerun", f"save:{rrd}"],
        summary=summary,
        key=deploy_key,
    )
    ctl = procs(args, tmp_path, "control")
    # Until the spring has drawn on the tank under applied actions, however long that takes.
    with monitor([_ep(port), _ep(port2)]) as live_counters:
        end = time.monotonic() + RUN_TIMEOUT
        while True:
            live = _query(live_counters, KEYS["control_info"])
            if live and live["actions_applied"] >= 10 and live["ticks"] >= 2000:
                break
            assert ctl.p.poll() is None and time.monotonic() < end, f"{live}\n{ctl.text()}"
            time.sleep(0.1)
    ctl.p.send_signal(signal.SIGINT)
    assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    assert s["tank_mode"] == "filter" and s["config"]["name"] == "eb6-ef5"
    assert s["auth"] == {"mode": "hmac-sha256", "key_id": auth.key_id.hex()}
    assert "insecure" not in ctl.err.read_text().lower()
    assert s["exit"] == "stopped"
    assert s["ticks"] > 0 and s["observations_published"] > 0
    assert s["actions_applied"] > 0, s
    assert s["policy_versions"] == [0]
    assert set(s["dropped"]) <= {"stale", "wrong_episode"}, s["dropped"]  # under heavy load
    t = s["timing"]  # one latency per applied action, one age per tick with an action
    assert t["obs_to_action_ms"]["n"] == s["actions_applied"]
    assert 0 < t["action_age_ms"]["n"] <= s["ticks"] - s["hold_ticks"] + s["episodes"] + 1
    assert t["obs_to_action_ms"]["p50"] > 0 and t["inference_ms"]["p50"] > 0
    # The summary is also the last stdout line.
    assert json.loads(ctl.out.read_text().strip().splitlines()[-1])["ticks"] == s["ticks"]
    rows = read_entities(rrd)
    assert rows.get("/tank/energy", 0) == s["ticks"], rows
    assert read_entities(rrd, static=True).get("/maze/walls") == 1
    for entity in (
        "/tank/flow",
        "/tank/flow_limit",
        "/filter/alpha",
        "/stiffness/k1",
        "/stiffness/k2",
        "/wrench/force",
        "/wrench/force_limit",
        "/tool/path",
        "/events",
    ):
        assert rows.get(entity, 0) > 0, (entity, rows)
    # The recorded traces show the passivity layer's guarantee (filter mode, eb6-ef5).
    ticks, energy = read_scalars(rrd, "tank/energy")
    np.testing.assert_array_equal(ticks, np.arange(1, s["ticks"] + 1))
    assert energy.min() >= 0.0 and energy.max() <= 6.0
    _, flow = read_scalars(rrd, "tank/flow")
    assert flow.min() < 0.0, "the spring never drew on the tank"
    assert flow.min() >= -0.5 - 1e-6
    _, alpha = read_scalars(rrd, "filter/alpha")
    assert alpha.min() >= 0.0 and alpha.max() <= 1.0
    # The info queryable answers while the server runs.
    with zenoh.open(session_config(connect=[_ep(port)])) as session:
        info = None
        for _ in range(20):
            info = _server_info(session)
            if info:
                break
            time.sleep(0.1)
    assert info is not None, server.text()
    assert info["protocol_version"] == P.PROTOCOL_VERSION
    assert info["auth"] == s["auth"] and info["counters"]["dropped_total"] == 0
    assert info["policy_version"] == 0 and info["checkpoint"].endswith("ckpt")
    assert info["config"]["obs_dim"] == 9 and info["task"] == "maze"
    assert info["counters"]["actions"] >= s["actions_applied"]


def test_hot_switch_then_server_dies(
    tmp_path,
    procs,
    serve_args,
    control_args,
    port,
    port2,
    checkpoint,
    summary_of,
    deploy_key,
    monitor,
):
    """The server switches checkpoints under load; killed, the controller holds and goes on."""
    from actors.agents import maze_agent_config
    from learner import Agent, save_checkpoint

    ckpt = tmp_path / "ckpt"
    shutil.copytree(checkpoint, ckpt)
    args = serve_args(_ep(port), checkpoint=ckpt, reload_s=0.2, key=deploy_key)
    server = procs(args, tmp_path, "serve")
    server.wait_for('"event": "ready"', START_TIMEOUT)
    summary = tmp_path / "summary.json"
    ctl_port = port2
    args = control_args(
        _ep(port),
        listen=_ep(ctl_port),
        duration=60,
        max_action_age_ms=300,
        summary=summary,
        key=deploy_key,
    )
    ctl = procs(args, tmp_path, "control")

    def wait_for(session, key: str, ok, what: str) -> dict:
        end = time.monotonic() + RUN_TIMEOUT
        while time.monotonic() < end:
            info = _query(session, key)
            if info and ok(info):
                return info
            assert ctl.p.poll() is None, f"control ended before {what}:\n{ctl.text()}"
            time.sleep(0.1)
        pytest.fail(f"{what} never happened:\n{server.text()}\n{ctl.text()}")

    with monitor([_ep(port), _ep(ctl_port)]) as session:
        wait_for(
            session, KEYS["control_info"], lambda i: i["actions_applied"] >= 3, "3 actions applied"
        )
        newer = Agent(maze_agent_config(seed=1))
        newer.version = 3
        save_checkpoint(ckpt, newer)
        wait_for(session, KEYS["info"], lambda i: i["reloads"] == 1, "the reload")
        # Fresh actions of the new version, not a hold (how soon depends on the machine's load).
        wait_for(
            session,
            KEYS["control_info"],
            lambda i: 3 in i["policy_versions"] and i["hold_ticks_trailing"] < 300,
            "a fresh action of version 3",
        )
        server.kill()
        # The control process goes on ticking and holds (300 ms age limit).
        live = wait_for(
            session,
            KEYS["control_info"],
            lambda i: i["hold_ticks_trailing"] > 500,
            "a hold after the kill",
        )
        assert live["holds_entered"] >= 1 and live["running"], live
    ctl.p.send_signal(signal.SIGINT)
    assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    assert s["exit"] == "stopped"
    assert s["policy_versions"][-1] == 3 and s["actions_applied"] >= 4, s
    assert s["hold_ticks_trailing"] >= live["hold_ticks_trailing"], s
    assert s["ticks"] > s["last_applied_tick"] + 500, s


def test_bad_payloads_are_counted_and_never_applied(
    tmp_path, procs, control_args, port, summary_of, deploy_key, auth
):
    """Malformed payloads, even signed with the deployment key (a buggy key holder), are each
    dropped with their reason; one well-formed, fresh action is the only one applied."""
    summary = tmp_path / "summary.json"
    # The test listens in the server's place; the controller connects to it.
    with zenoh.open(session_config(listen=[_ep(port)])) as session:
        obs_sub = session.declare_subscriber(KEYS["obs"], zenoh.handlers.RingChannel(1))
        pub = session.declare_publisher(KEYS["action"])
        args = control_args(
            _ep(port),
            layer="off",
            duration=60,
            max_action_age_ms=2000,
            summary=summary,
            key=deploy_key,
        )
        ctl = procs(args, tmp_path, "control")

        def latest_obs(timeout: float) -> P.Observation:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                sample = obs_sub.try_recv()
                if sample is not None:
                    return P.decode_observation(sample.payload.to_bytes(), auth)
                assert ctl.p.poll() is None, ctl.text()
                time.sleep(0.01)
            pytest.fail(f"no observation from control:\n{ctl.text()}")

        def valid(o: P.Observation, a=(0.1, 0.1, 0.0, 0.0), episode=None) -> bytearray:
            ids = (o.seq, o.t_obs_ns, o.episode if episode is None else episode, o.stream)
            return bytearray(
                P.encode_action(
                    ids, np.array(a), t_recv_ns=0, t_send_ns=0, policy_version=1, auth=auth
                )
            )

        def bad_payloads(obs: P.Observation) -> dict[str, bytes]:
            """Each malformed kind, built as an answer to a real observation."""

            def patch(fmt: str, offset: int, value, sign: bool = True) -> bytes:
                buf = valid(obs)
                struct.pack_into(fmt, buf, offset, value)
                body = bytes(buf[: -P.MAC_SIZE])
                return body + (auth.mac(body) if sign else bytes(buf[-P.MAC_SIZE :]))

            return {
                "truncated": bytes(valid(obs)[:50]),
                "oversized": bytes(valid(obs)) + b"\0" * 2048,
                "bad_magic": b"NOPE" + bytes(valid(obs)[4:]),
                "bad_version": patch("<H", 4, 99, sign=False),
                "bad_shape": patch("<H", 28, 3),
                "non_finite": patch("<f", 80, float("nan")),
                "non_finite_inf": patch("<f", 88, float("inf")),
                "unknown_seq": bytes(
                    P.encode_action(
                        (10**9, 1, 0, obs.stream),
                        np.zeros(4),
                        t_recv_ns=0,
                        t_send_ns=0,
                        policy_version=1,
                        auth=auth,
                    )
                ),
                "wrong_episode": bytes(valid(obs, episode=obs.episode + 1)),
            }

        bad = [k for k in bad_payloads(latest_obs(START_TIMEOUT)) if k != "non_finite_inf"]

        def control_info() -> dict | None:
            for reply in session.get(KEYS["control_info"], timeout=1.0):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
            return None

        # Send every kind until the controller has counted each (its live counters).
        deadline = time.monotonic() + RUN_TIMEOUT
        while True:
            for payload in bad_payloads(latest_obs(10.0)).values():
                pub.put(payload)
                time.sleep(0.01)
            live = control_info()
            if live and all(live["dropped"].get(r, 0) for r in bad):
                break
            assert ctl.p.poll() is None, ctl.text()
            assert time.monotonic() < deadline, f"drops never all counted: {live}"
        assert live["running"] and live["actions_applied"] == 0, live
        # One well-formed, fresh action last: the path works, and it is the only one applied.
        while True:
            pub.put(bytes(valid(latest_obs(10.0))))
            live = control_info()
            if live and live["actions_applied"] >= 1:
                break
            assert time.monotonic() < deadline, f"valid action never applied: {live}"
        ctl.p.send_signal(signal.SIGINT)  # a clean stop: summary written, exit code 0
        assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    assert s["exit"] == "stopped" and s["tank_mode"] == "monitor"
    for reason in bad:
        assert s["dropped"].get(reason, 0) >= 1, (reason, s["dropped"])
    assert s["actions_applied"] >= 1, s
    assert s["policy_versions"] == [1]
    # Every payload received was either dropped with a reason or one of the valid ones.
    assert s["payloads_received"] == s["dropped_total"] + s["actions_applied"]
    assert s["dropped_total"] == sum(s["dropped"].values())
    assert set(s["dropped"]) - set(bad) <= {"stale", "out_of_order"}, s["dropped"]

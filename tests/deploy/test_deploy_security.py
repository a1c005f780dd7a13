"""Who may drive the robot, and what a flood costs: ``serve`` and ``control`` as real processes,
attackers as real Zenoh sessions and processes on 127.0.0.1.

A peer that reaches the controller sees its observations (they are signed, not encrypted) and
can answer them with the right ids; only a holder of the deployment key gets an action applied.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy import protocol as P
from deploy.auth import Credentials
from deploy.transport import session_config

# Real processes on real sessions: the end-to-end part of the suite.
pytestmark = pytest.mark.slow

KEYS = P.keys(P.DEFAULT_PREFIX)
# s: torch + MuJoCo imports; on a 2-core machine loaded eight times over they took 90 s and more.
START_TIMEOUT = 180
# s: a bound on "never happened", start-up of a process included (imports take most of
# START_TIMEOUT on a loaded 2-core machine); never a speed goal.
RUN_TIMEOUT = 300
FULL_STIFFNESS = (1.0, 1.0, 1.0, 1.0)  # +3 cm, the stiffest spring: the forged push
FORGED_VERSION = 666


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _control_info(session) -> dict | None:
    for reply in session.get(KEYS["control_info"], timeout=1.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def _wait_info(session, ctl, ok, what: str, timeout: float = RUN_TIMEOUT, act=None) -> dict:
    """The controller's live counters once ``ok`` holds (``act()`` runs before each look)."""
    end = time.monotonic() + timeout
    live = None
    while time.monotonic() < end:
        if act is not None:
            act()
        live = _control_info(session)
        if live and ok(live):
            return live
        assert ctl.p.poll() is None, f"control ended before {what}:\n{ctl.text()}"
        time.sleep(0.05)
    pytest.fail(f"{what} never happened: {live}\n{ctl.text()}")


def _latest(sub) -> P.Observation | None:
    """The newest observation the subscriber holds, read without checking its MAC (as an
    attacker reads it)."""
    sample = sub.try_recv()
    return None if sample is None else P.decode_observation(sample.payload.to_bytes())


def _forgeries(o: P.Observation, auth: P.MessageAuth) -> dict[str, bytes]:
    """Full-stiffness answers to a real observation, with its exact ids, as a peer without
    the key can make them."""

    def answer(signer: P.MessageAuth = P.NO_AUTH) -> bytes:
        return P.encode_action(
            o,
            np.array(FULL_STIFFNESS),
            t_recv_ns=0,
            t_send_ns=0,
            policy_version=FORGED_VERSION,
            auth=signer,
        )

    unsigned = answer()
    return {
        "unauthenticated": unsigned,
        "wrong_key": answer(P.MessageAuth(Credentials.generate())),
        # Our key id (it travels in the clear), a MAC made up.
        "bad_mac": unsigned[:40] + auth.key_id + unsigned[48 : -P.MAC_SIZE] + os.urandom(32),
    }


@pytest.fixture
def attack(tmp_path, procs, control_args, port, port2):
    """``with attack(summary, **auth) as (ctl, attacker, seen, forged_pub)``: ``control``
    started (`auth`: ``control_args``'s ``key=`` or ``insecure=``, ``layer=``), connecting to
    ``port``; and an attacker's Zenoh session on the controller's own --listen endpoint
    (``port2``) with a subscriber of the newest observation and an action publisher. The end
    of the block closes the session; the controller goes on running."""

    @contextlib.contextmanager
    def start(summary, **auth):
        args = control_args(
            _ep(port),
            listen=_ep(port2),
            duration=90,
            max_action_age_ms=3000,
            summary=summary,
            **auth,
        )
        ctl = procs(args, tmp_path, "control")
        with zenoh.open(session_config(connect=[_ep(port2)])) as attacker:
            seen = attacker.declare_subscriber(KEYS["obs"], zenoh.handlers.RingChannel(1))
            yield ctl, attacker, seen, attacker.declare_publisher(KEYS["action"])

    return start


def test_forged_and_replayed_actions_are_never_applied(
    tmp_path, attack, port, deploy_key, auth, summary_of
):
    summary = tmp_path / "summary.json"
    # The test's key holder listens where the controller connects (the server's place); the
    # attacker connects to the controller's own --listen endpoint.
    with zenoh.open(session_config(listen=[_ep(port)])) as holder:
        holder_obs = holder.declare_subscriber(KEYS["obs"], zenoh.handlers.RingChannel(1))
        holder_pub = holder.declare_publisher(KEYS["action"])
        with attack(summary, layer="on", key=deploy_key) as (ctl, attacker, seen, forged_pub):
            kinds = itertools.cycle(P.AUTH_REASONS)

            def forge() -> None:
                # One forgery per observation: Zenoh's per-peer rate limit would drop a second
                # one sent right behind it.
                if (o := _latest(seen)) is not None:
                    forged_pub.put(_forgeries(o, auth)[next(kinds)])

            live = _wait_info(
                attacker,
                ctl,
                lambda i: all(i["dropped"].get(r, 0) >= 3 for r in P.AUTH_REASONS),
                "forgeries counted",
                act=forge,
            )
            assert live["actions_applied"] == 0 and live["hold_ticks_trailing"] == live["ticks"]
            # One real action from the key holder ...
            real: list[bytes] = []

            def answer() -> None:
                if not real and (o := _latest(holder_obs)) is not None:
                    real.append(
                        P.encode_action(
                            o,
                            np.array([0.0, 0.0, -1.0, -1.0]),
                            t_recv_ns=0,
                            t_send_ns=0,
                            policy_version=1,
                            auth=auth,
                        )
                    )
                    holder_pub.put(real[0])

            _wait_info(
                attacker, ctl, lambda i: i["actions_applied"] == 1, "the real action", act=answer
            )

            # ... recorded and played back by the attacker, again and again.
            def replay() -> None:
                forged_pub.put(real[0])
                time.sleep(0.01)  # past the rate limit

            live = _wait_info(
                attacker,
                ctl,
                lambda i: i["dropped"].get("replay", 0) >= 5,
                "replays counted",
                act=replay,
            )
            assert live["actions_applied"] == 1, live
        ctl.p.send_signal(signal.SIGINT)
        assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    assert s["exit"] == "stopped" and s["auth"]["key_id"] == auth.key_id.hex()
    assert s["actions_applied"] == 1 and s["policy_versions"] == [1], s
    for reason in (*P.AUTH_REASONS, "replay"):
        assert s["dropped"].get(reason, 0) >= 3, (reason, s["dropped"])
    assert s["payloads_received"] == s["dropped_total"] + s["actions_applied"]


def test_insecure_mode_says_so_and_applies_anyones_actions(tmp_path, attack, summary_of):
    """The attack of the test above works against ``--insecure-no-auth``: that is the mode's
    point, and it says so at start."""
    summary = tmp_path / "summary.json"
    with attack(summary, insecure=True) as (ctl, attacker, seen, forged_pub):

        def forge() -> None:
            if (o := _latest(seen)) is not None:
                forged_pub.put(_forgeries(o, P.NO_AUTH)["unauthenticated"])

        _wait_info(
            attacker, ctl, lambda i: i["actions_applied"] >= 1, "a forged action applied", act=forge
        )
    ctl.p.send_signal(signal.SIGINT)
    assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    assert s["auth"] == {"mode": "none", "key_id": None}
    assert FORGED_VERSION in s["policy_versions"]
    err = ctl.err.read_text()
    assert "WARNING: --insecure-no-auth" in err and "can have its actions applied" in err


def _flood(
    procs,
    tmp_path,
    endpoint: str,
    key: str,
    size: int,
    seconds: float,
    name: str,
    magic: str = "PRLA",
):
    peer = str(Path(__file__).with_name("flood_peer.py"))
    proc = procs([peer, endpoint, key, str(size), str(seconds), magic], tmp_path, name, raw=True)
    proc.wait_for('"event": "ready"', START_TIMEOUT)
    return proc


def test_flood_neither_displaces_real_actions_nor_gets_junk_applied(
    tmp_path,
    procs,
    control_args,
    serve_args,
    port,
    port2,
    checkpoint,
    deploy_key,
    summary_of,
    monitor,
):
    """1 MB payloads, then forged 128-byte actions as fast as a peer can put them, on the
    controller's own endpoint; then forged observations at the server. Every real action the
    server sends reaches the gate, none of the junk is applied, and the loop keeps running.

    Behaviour only: how many ticks meet their deadline under a flood depends on the machine
    and what else it runs (`passive-rl bench deploy` measures it)."""
    args = serve_args(_ep(port), checkpoint=checkpoint, reload_s=0, key=deploy_key)
    server = procs(args, tmp_path, "serve")
    server.wait_for('"event": "ready"', START_TIMEOUT)
    summary = tmp_path / "summary.json"
    args = control_args(
        _ep(port),
        listen=_ep(port2),
        duration=600,
        max_action_age_ms=1000,
        summary=summary,
        key=deploy_key,
    )
    ctl = procs(args, tmp_path, "control")
    phases = {}
    junk = ("oversized", "truncated", "bad_magic", "bad_version", *P.AUTH_REASONS)
    keys = (
        "ticks",
        "observations_published",
        "actions_applied",
        "payloads_received",
        "hold_ticks",
    )
    with monitor([_ep(port2), _ep(port)]) as live_counters:
        _wait_info(live_counters, ctl, lambda i: i["actions_applied"] >= 5, "5 actions applied")

        def server_actions() -> int:
            end = time.monotonic() + RUN_TIMEOUT
            while time.monotonic() < end:
                for reply in live_counters.get(KEYS["info"], timeout=1.0):
                    if reply.ok is not None:
                        return json.loads(reply.ok.payload.to_bytes())["counters"]["actions"]
            pytest.fail(f"no answer from the server:\n{server.text()}")

        def genuine(live: dict) -> int:
            return live["payloads_received"] - sum(live["dropped"].get(r, 0) for r in junk)

        def measured(name: str, endpoint: str, key_expr: str, size: int, magic: str = "PRLA"):
            flooder = None
            if size:  # floods until stopped, past the end of the window
                flooder = _flood(procs, tmp_path, endpoint, key_expr, size, 600.0, name, magic)
            # The server's window nests in the controller's (controller first at the start,
            # last at the end, once every action the server counted has arrived), so how long
            # a query or a delivery takes under load does not matter.
            before = _control_info(live_counters) or _wait_info(
                live_counters, ctl, bool, "live counters"
            )
            sent_before = server_actions()
            end = time.monotonic() + RUN_TIMEOUT
            while (sent_after := server_actions()) < sent_before + 20:
                assert ctl.p.poll() is None and time.monotonic() < end, ctl.text()
                time.sleep(0.1)
            # Every action the server sent by now reaches the gate (but for those in flight at
            # the window's start): none is pushed out of the ring by the junk. An action lost in
            # the flood never arrives, and the wait fails.
            after = _wait_info(
                live_counters,
                ctl,
                lambda i: genuine(i) - genuine(before) >= sent_after - sent_before - 3,
                f"the server's actions of the {name} phase at the gate",
            )
            if flooder is not None:
                flooder.p.send_signal(signal.SIGINT)
                assert flooder.wait(60) == 0, flooder.text()
            phases[name] = {k: after[k] - before[k] for k in keys}
            phases[name]["dropped"] = {
                r: after["dropped"].get(r, 0) - before["dropped"].get(r, 0)
                for r in after["dropped"]
            }
            phases[name]["server_actions"] = sent_after - sent_before
            phases[name]["genuine"] = genuine(after) - genuine(before)

        measured("quiet", "", "", 0)  # the same measurement without a flood, for comparison
        measured("big", _ep(port2), KEYS["action"], 1_000_000)
        measured("small", _ep(port2), KEYS["action"], P.ACTION_SIZE)
        measured("obs", _ep(port), KEYS["obs"], P.OBS_SIZE, magic="PRLO")
    ctl.p.send_signal(signal.SIGINT)
    assert ctl.wait(RUN_TIMEOUT) == 0, ctl.text()
    s = summary_of(summary, ctl)
    (tmp_path / "phases.json").write_text(json.dumps(phases, indent=1))
    print(json.dumps({"phases": phases, "realtime": s.get("realtime")}))
    for name, ph in phases.items():
        # The loop kept running and applying the server's actions through every flood.
        assert ph["actions_applied"] >= 1 and ph["ticks"] > 0, (name, ph)
        assert ph["observations_published"] >= 1, (name, ph)
    small = phases["small"]
    assert small["dropped"].get("wrong_key", 0) >= 1, small
    assert phases["big"]["dropped"].get("oversized", 0) == 0  # never reached Python
    assert s["policy_versions"] == [0]
    with zenoh.open(session_config(connect=[_ep(port)])) as session:
        info = None
        for _ in range(20):
            replies = [r.ok for r in session.get(KEYS["info"], timeout=1.0) if r.ok is not None]
            if replies:
                info = json.loads(replies[0].payload.to_bytes())
                break
    assert info is not None, server.text()
    assert info["counters"]["dropped"].get("wrong_key", 0) >= 1, info  # the forged observations


def test_zenohs_rate_limit_bounds_what_one_peer_gets_through(port):
    """``session_config``'s ingress rate limit, on its own: a peer that puts tens of thousands
    of actions as fast as it can gets at most ``RATE_LIMIT_HZ`` a second through (and a
    burst's worth), however fast this machine let it send them."""
    from deploy.transport import RATE_LIMIT_HZ

    n = 40_000
    count = [0]
    with zenoh.open(session_config(listen=[_ep(port)])) as receiver:
        sub = receiver.declare_subscriber(
            KEYS["action"], lambda _s: count.__setitem__(0, count[0] + 1)
        )
        with zenoh.open(session_config(connect=[_ep(port)])) as sender:
            end = time.monotonic() + RUN_TIMEOUT
            while not list(sender.info.peers_zid()):
                assert time.monotonic() < end, "the sender never connected"
                time.sleep(0.05)
            # Blocking, so that every put leaves the sender: what is lost is the limit's.
            pub = sender.declare_publisher(
                KEYS["action"], congestion_control=zenoh.CongestionControl.BLOCK
            )
            payload = b"PRLA" + bytes(P.ACTION_SIZE - 4)
            t0 = time.monotonic()
            for _ in range(n):
                pub.put(payload)
            sent_s = time.monotonic() - t0
            # Wait until the deliveries stop (what was let through has arrived).
            last, still = -1, time.monotonic()
            while time.monotonic() - still < 1.0:
                if count[0] != last:
                    last, still = count[0], time.monotonic()
                time.sleep(0.05)
            window_s = still - t0
        sub.undeclare()
    got = count[0]
    print(json.dumps({"sent": n, "sent_s": sent_s, "got": got, "window_s": window_s}))
    assert got >= 1, "nothing arrived"
    # Whatever rate the sender reached, no more than the limit's got through; sending 40,000
    # puts at the limit would take 20 s, so on any machine that sends faster most are dropped.
    assert got <= RATE_LIMIT_HZ * window_s + 100, (got, window_s)

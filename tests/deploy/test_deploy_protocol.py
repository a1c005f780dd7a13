"""Payload layout, message authentication, rejection of every malformed kind, the action gate,
key files, endpoints and the hold rule."""

from __future__ import annotations

import hmac
import os
import struct

import numpy as np
import pytest

from deploy import protocol as P
from deploy.auth import Credentials, load_key, write_key
from deploy.controller import ControlSettings
from deploy.core import ControlCore
from deploy.gate import ActionGate
from deploy.transport import check_endpoint, is_loopback

OBS = np.arange(9, dtype=np.float32) / 10
AUTH = P.MessageAuth(Credentials(bytes(range(32))))


def _action(
    seq=7, t_obs=123_456, episode=2, a=(0.5, -0.5, 1.0, -1.0), stream=0, auth=P.NO_AUTH
) -> bytes:
    return P.encode_action(
        (seq, t_obs, episode, stream),
        np.array(a),
        t_recv_ns=1,
        t_send_ns=2,
        policy_version=5,
        risk=0.25,
        recovery=True,
        auth=auth,
    )


def _resign(buf: bytes | bytearray, auth: P.MessageAuth = AUTH) -> bytes:
    body = bytes(buf[: -P.MAC_SIZE])
    return body + auth.mac(body)


def test_round_trip_and_sizes():
    raw = P.encode_observation(3, -42, 1, OBS, stream=99, auth=AUTH)
    assert len(raw) == P.OBS_SIZE == 116
    o = P.decode_observation(raw, AUTH)
    assert (o.seq, o.t_obs_ns, o.episode, o.stream) == (3, -42, 1, 99)
    np.testing.assert_array_equal(o.obs, OBS)
    a = P.decode_action(_action(stream=99, auth=AUTH), AUTH)
    assert len(_action()) == P.ACTION_SIZE == 128
    assert (a.seq, a.t_obs_ns, a.episode, a.policy_version, a.stream) == (7, 123_456, 2, 5, 99)
    assert (a.t_recv_ns, a.t_send_ns, a.recovery) == (1, 2, True)
    assert a.risk == pytest.approx(0.25)
    np.testing.assert_allclose(a.action, [0.5, -0.5, 1.0, -1.0])
    # An Observation answered directly carries its ids over.
    a = P.decode_action(
        P.encode_action(o, np.zeros(4), t_recv_ns=0, t_send_ns=0, policy_version=0, auth=AUTH), AUTH
    )
    assert (a.seq, a.t_obs_ns, a.episode, a.stream) == (3, -42, 1, 99)
    # Documented offsets: magic, version, seq, n, stream, key id, policy version, action, MAC.
    raw = _action(stream=99, auth=AUTH)
    assert raw[:4] == b"PRLA" and struct.unpack_from("<H", raw, 4)[0] == P.PROTOCOL_VERSION == 2
    assert struct.unpack_from("<Q", raw, 8)[0] == 7
    assert struct.unpack_from("<H", raw, 28)[0] == 4
    assert struct.unpack_from("<Q", raw, 32)[0] == 99
    assert raw[40:48] == AUTH.key_id == AUTH.credentials.id
    assert struct.unpack_from("<Q", raw, 64)[0] == 5
    assert struct.unpack_from("<4f", raw, 80) == (0.5, -0.5, 1.0, -1.0)
    assert raw[96:] == hmac.digest(
        bytes(range(32)), b"passive-rl/2\0passive_rl/deploy\0" + raw[:96], "sha256"
    )
    # Unsigned (insecure mode): key id 0, zero MAC.
    assert _action()[40:48] == bytes(8) and _action()[96:] == bytes(32)
    # Finite values outside [-1, 1] are clipped.
    np.testing.assert_allclose(P.decode_action(_action(a=(3, -3, 0, 0))).action, [1, -1, 0, 0])


def _bad_payloads() -> dict[str, list[bytes]]:
    """Every kind, signed with AUTH where the fault is after the MAC check (a key holder's bug)."""
    good = _action(auth=AUTH)
    wrong_version = bytearray(good)
    struct.pack_into("<H", wrong_version, 4, 1)  # the previous, unsigned protocol
    bad_n = bytearray(good)
    struct.pack_into("<H", bad_n, 28, 5)
    nan = bytearray(good)
    struct.pack_into("<f", nan, 80, float("nan"))
    inf = bytearray(good)
    struct.pack_into("<f", inf, 92, float("-inf"))
    nan_risk = bytearray(good)
    struct.pack_into("<f", nan_risk, 72, float("nan"))
    tampered = bytearray(good)
    tampered[80] ^= 0x40  # one bit of the action
    other_key = P.MessageAuth(Credentials(bytes(32)))
    other_prefix = P.MessageAuth(AUTH.credentials, prefix="elsewhere")
    return {
        "truncated": [b"", good[:3], good[:20], good[:70], good[:-1]],
        "oversized": [good + b"\0", b"PRLA" + b"\0" * 5000],
        "bad_magic": [b"XXXX" + good[4:], P.encode_observation(1, 1, 0, OBS, auth=AUTH)],
        "bad_version": [bytes(wrong_version)],
        "unauthenticated": [_action()],
        "wrong_key": [_action(auth=other_key)],
        "bad_mac": [
            bytes(tampered),
            _action(auth=other_prefix),
            good[:40] + AUTH.key_id + bytes(P.ACTION_SIZE - 48),
        ],
        "bad_shape": [_resign(bad_n)],
        "non_finite": [_resign(nan), _resign(inf), _resign(nan_risk)],
    }


@pytest.mark.parametrize("reason", P.DROP_REASONS)
def test_malformed_actions_are_rejected_with_reason(reason):
    for payload in _bad_payloads()[reason]:
        with pytest.raises(P.ProtocolError) as e:
            P.decode_action(payload, AUTH)
        assert e.value.reason == reason, (payload, e.value)


def test_a_protocol_error_survives_a_copy_and_a_pickle():
    import copy
    import pickle

    with pytest.raises(P.ProtocolError) as e:
        P.decode_action(b"short", AUTH)
    for again in (copy.copy(e.value), pickle.loads(pickle.dumps(e.value))):
        assert type(again) is P.ProtocolError and str(again) == str(e.value)
        assert (again.reason, again.detail) == (e.value.reason, e.value.detail)


def test_without_a_key_nothing_is_verified_and_with_one_everything_is():
    # The insecure reader takes any well-formed message, signed or not.
    assert P.decode_action(_action()).seq == 7
    assert P.decode_action(_action(auth=AUTH)).seq == 7
    # The keyed reader takes only its own key's messages, and each byte counts.
    good = _action(auth=AUTH)
    assert P.decode_action(good, AUTH).seq == 7
    for i in range(len(good)):
        flipped = bytearray(good)
        flipped[i] ^= 1
        with pytest.raises(P.ProtocolError):
            P.decode_action(bytes(flipped), AUTH)
    # An observation's MAC does not make an action out of it.
    obs = P.encode_observation(7, 123_456, 2, OBS, auth=AUTH)
    with pytest.raises(P.ProtocolError, match="bad_magic"):
        P.decode_action(obs, AUTH)
    assert bytes(range(32)).hex() not in repr(AUTH) + repr(AUTH.credentials)


def test_malformed_observations_are_rejected():
    good = P.encode_observation(1, 2, 3, OBS)
    nan = bytearray(good)
    struct.pack_into("<f", nan, 48, float("nan"))
    for payload, reason in (
        (good[:-4], "truncated"),
        (good + b"x", "oversized"),
        (_action(), "bad_magic"),
        (bytes(nan), "non_finite"),
    ):
        with pytest.raises(P.ProtocolError) as e:
            P.decode_observation(payload)
        assert e.value.reason == reason
    signed = P.encode_observation(1, 2, 3, OBS, auth=AUTH)
    signed_nan = bytearray(signed)
    struct.pack_into("<f", signed_nan, 48 + 4 * 8, float("nan"))
    for payload, reason in (
        (good, "unauthenticated"),
        (_resign(signed_nan), "non_finite"),
        (signed[:-1] + bytes([signed[-1] ^ 1]), "bad_mac"),
    ):
        with pytest.raises(P.ProtocolError) as e:
            P.decode_observation(payload, AUTH)
        assert e.value.reason == reason
    with pytest.raises(ValueError):
        P.encode_observation(1, 2, 3, OBS[:5])


def test_keys_and_endpoints():
    assert P.keys("a/b/") == {
        "obs": "a/b/obs",
        "action": "a/b/action",
        "info": "a/b/policy/info",
        "control_info": "a/b/control/info",
    }
    for bad in ("", "a/*", "x/$y"):
        with pytest.raises(ValueError):
            P.keys(bad)
    assert check_endpoint("tcp/127.0.0.1:7447")
    for bad in (
        "127.0.0.1:7447",
        "udp/127.0.0.1:1",
        "tcp/127.0.0.1:0",
        "tcp/h:70000",
        "tcp/[zz::1]:7447",
    ):
        with pytest.raises(ValueError):
            check_endpoint(bad)
        with pytest.raises(ValueError):
            check_endpoint(bad, allow_remote=True)
    # Off the loopback interface only when asked for.
    for local in ("tcp/127.0.0.1:1", "tcp/127.3.2.1:7447", "tcp/[::1]:7447", "tcp/localhost:7"):
        assert is_loopback(local) and check_endpoint(local) == local
    for remote in (
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "tcp/192.168.1.20:7447",
        "tcp/policy-server:7447",
        "tcp/10.0.0.1:1",
        "tcp/[fe80::1]:7447",
    ):
        assert not is_loopback(remote)
        with pytest.raises(ValueError, match="--allow-remote"):
            check_endpoint(remote)
        assert check_endpoint(remote, allow_remote=True) == remote
    assert ControlSettings().max_action_age_ms == 250.0  # 2.5 policy periods at 10 Hz
    assert ControlSettings(policy_rate=5).max_action_age_ms == 500.0
    assert ControlSettings(policy_rate=20).ticks_per_policy == 50
    with pytest.raises(ValueError):
        ControlSettings(policy_rate=0)
    with pytest.raises(ValueError):
        ControlSettings(max_action_age_ms=float("nan"))


def test_gate_accepts_only_fresh_answers_to_published_observations():
    gate = ActionGate(max_age_ns=100_000_000, auth=AUTH, stream=42)

    def act(**kw) -> bytes:
        return _action(**{"stream": 42, "auth": AUTH, **kw})

    gate.new_episode(2)
    gate.publish(7, 1_000)
    gate.publish(8, 2_000)
    gate.publish(9, 3_000)
    assert gate.offer(act(seq=10, t_obs=3_000), 5_000) is None  # never published
    assert gate.offer(act(seq=7, t_obs=999), 5_000) is None  # timestamp does not match
    assert gate.offer(act(seq=7, t_obs=1_000, stream=41), 5_000) is None  # another run's
    assert gate.offer(act(seq=7, t_obs=1_000, episode=1), 5_000) is None
    assert gate.offer(act(seq=8, t_obs=2_000), 2_000 + 200_000_000) is None  # too old
    assert gate.offer(_action(seq=8, t_obs=2_000, stream=42), 10_000) is None  # unsigned
    assert gate.offer(act(seq=8, t_obs=2_000), 10_000) is not None
    assert gate.offer(act(seq=8, t_obs=2_000), 10_000) is None  # the same again: a replay
    assert gate.offer(act(seq=7, t_obs=1_000), 10_000) is None  # older than the applied
    assert gate.offer(b"junk", 10_000) is None
    assert gate.offer(act(seq=9, t_obs=3_000) + b"\0" * 2000, 10_000) is None
    assert gate.dropped == {
        "unknown_seq": 3,
        "wrong_episode": 1,
        "stale": 1,
        "replay": 1,
        "out_of_order": 1,
        "truncated": 1,
        "unauthenticated": 1,
        "oversized": 1,
    }
    assert gate.offer(act(seq=9, t_obs=3_000), 10_000).seq == 9


def test_key_files(tmp_path):
    path = tmp_path / "k" / "deploy.key"
    path.parent.mkdir()
    creds = write_key(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_key(path) == creds and len(creds.key) == 32
    assert creds.key.hex() not in repr(creds)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        write_key(path)
    assert load_key(path) == creds  # untouched
    for mode in (0o640, 0o604, 0o644, 0o660):
        os.chmod(path, mode)
        with pytest.raises(ValueError, match="group or others"):
            load_key(path)
    os.chmod(path, 0o400)
    assert load_key(path) == creds
    link = tmp_path / "link.key"
    link.symlink_to(path)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(link)  # no symlinks: the file checked is the file read
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    bad.chmod(0o600)
    with pytest.raises(ValueError, match="hex digits"):
        load_key(bad)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(tmp_path / "missing.key")
    assert Credentials.generate().id != creds.id


def test_server_answers_each_observation_once(checkpoint):
    from deploy.server import PolicyServer

    server = PolicyServer(checkpoint, auth=AUTH)
    first = P.encode_observation(5, 100, 0, OBS, stream=7, auth=AUTH)
    out = server.handle(first)
    assert P.decode_action(out, AUTH).stream == 7
    assert server.handle(first) is None  # replayed
    assert server.handle(P.encode_observation(4, 200, 0, OBS, stream=7, auth=AUTH)) is None
    assert server.handle(P.encode_observation(5, 100, 0, OBS, stream=8, auth=AUTH)) is not None
    assert server.handle(P.encode_observation(1, 300, 1, OBS, stream=7, auth=AUTH)) is not None
    assert server.handle(P.encode_observation(9, 300, 1, OBS, stream=7)) is None  # unsigned
    assert server.handle(P.encode_observation(9, 1, 1, OBS, stream=7, auth=AUTH)) is not None
    assert server.info()["counters"]["dropped"] == {"replay": 2, "unauthenticated": 1}


def test_hold_moves_nothing_and_never_raises_stiffness():
    core = ControlCore("eb6-ef5", layer=True, seed=0)
    env = core.env
    k_reset = env.gains.k_action[:2]
    core.apply(np.array([1.0, 0.0, 1.0, 1.0]))  # +3 cm in x, maximal stiffness
    x_des = env.setpoint.copy()
    tip = env.data.site_xpos[env.scene.tip_site]
    assert x_des[0] == pytest.approx(tip[0] + 0.03)
    flows = [core.tick().flow_min for _ in range(5)]
    assert min(flows) < 0 and env.tank.energy < 6.0  # the spring drew on the tank
    core.hold()
    k_held = env.gains.k_action[:2]
    assert core.commanded is env.gains
    for _ in range(50):
        core.tick()
        assert env.gains.k_action[:2] == k_held
    np.testing.assert_array_equal(env.setpoint, x_des)  # no new displacement
    assert 0.0 <= env.tank.energy <= 6.0
    assert k_reset == (300.0, 300.0)

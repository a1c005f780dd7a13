"""Payload layout, rejection of every malformed kind, the action gate and the hold rule."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from deploy import protocol as P
from deploy.controller import ActionGate, ControlCore, ControlSettings
from deploy.transport import check_endpoint

OBS = np.arange(9, dtype=np.float32) / 10


def _action(seq=7, t_obs=123_456, episode=2, a=(0.5, -0.5, 1.0, -1.0)) -> bytes:
    return P.encode_action((seq, t_obs, episode), np.array(a), t_recv_ns=1, t_send_ns=2,
                           policy_version=5, risk=0.25, recovery=True)


def test_round_trip_and_sizes():
    raw = P.encode_observation(3, -42, 1, OBS)
    assert len(raw) == P.OBS_SIZE == 68
    o = P.decode_observation(raw)
    assert (o.seq, o.t_obs_ns, o.episode) == (3, -42, 1)
    np.testing.assert_array_equal(o.obs, OBS)
    a = P.decode_action(_action())
    assert len(_action()) == P.ACTION_SIZE == 80
    assert (a.seq, a.t_obs_ns, a.episode, a.policy_version) == (7, 123_456, 2, 5)
    assert (a.t_recv_ns, a.t_send_ns, a.recovery) == (1, 2, True)
    assert a.risk == pytest.approx(0.25)
    np.testing.assert_allclose(a.action, [0.5, -0.5, 1.0, -1.0])
    # Documented offsets: magic, version, seq, n.
    raw = _action()
    assert raw[:4] == b"PRLA" and struct.unpack_from("<H", raw, 4)[0] == P.PROTOCOL_VERSION
    assert struct.unpack_from("<Q", raw, 8)[0] == 7
    assert struct.unpack_from("<H", raw, 28)[0] == 4
    assert struct.unpack_from("<Q", raw, 48)[0] == 5
    # Finite values outside [-1, 1] are clipped.
    np.testing.assert_allclose(P.decode_action(_action(a=(3, -3, 0, 0))).action, [1, -1, 0, 0])


def _bad_payloads() -> dict[str, list[bytes]]:
    good = _action()
    wrong_version = bytearray(good)
    struct.pack_into("<H", wrong_version, 4, 2)
    bad_n = bytearray(good)
    struct.pack_into("<H", bad_n, 28, 5)
    nan = bytearray(good)
    struct.pack_into("<f", nan, 64, float("nan"))
    inf = bytearray(good)
    struct.pack_into("<f", inf, 76, float("-inf"))
    nan_risk = bytearray(good)
    struct.pack_into("<f", nan_risk, 56, float("nan"))
    return {
        "truncated": [b"", good[:3], good[:20], good[:70], good[:-1]],
        "oversized": [good + b"\0", b"PRLA" + b"\0" * 5000],
        "bad_magic": [b"XXXX" + good[4:], P.encode_observation(1, 1, 0, OBS)],
        "bad_version": [bytes(wrong_version)],
        "bad_shape": [bytes(bad_n)],
        "non_finite": [bytes(nan), bytes(inf), bytes(nan_risk)],
    }


@pytest.mark.parametrize("reason", P.DROP_REASONS)
def test_malformed_actions_are_rejected_with_reason(reason):
    for payload in _bad_payloads()[reason]:
        with pytest.raises(P.ProtocolError) as e:
            P.decode_action(payload)
        assert e.value.reason == reason, (payload, e.value)


def test_malformed_observations_are_rejected():
    good = P.encode_observation(1, 2, 3, OBS)
    nan = bytearray(good)
    struct.pack_into("<f", nan, 32, float("nan"))
    for payload, reason in ((good[:-4], "truncated"), (good + b"x", "oversized"),
                            (_action(), "bad_magic"), (bytes(nan), "non_finite")):
        with pytest.raises(P.ProtocolError) as e:
            P.decode_observation(payload)
        assert e.value.reason == reason
    with pytest.raises(ValueError):
        P.encode_observation(1, 2, 3, OBS[:5])


def test_keys_and_endpoints():
    assert P.keys("a/b/") == {"obs": "a/b/obs", "action": "a/b/action", "info": "a/b/policy/info",
                              "control_info": "a/b/control/info"}
    for bad in ("", "a/*", "x/$y"):
        with pytest.raises(ValueError):
            P.keys(bad)
    assert check_endpoint("tcp/127.0.0.1:7447")
    for bad in ("127.0.0.1:7447", "udp/127.0.0.1:1", "tcp/127.0.0.1:0", "tcp/h:70000"):
        with pytest.raises(ValueError):
            check_endpoint(bad)
    assert ControlSettings().max_action_age_ms == 250.0  # 2.5 policy periods at 10 Hz
    assert ControlSettings(policy_rate=5).max_action_age_ms == 500.0
    assert ControlSettings(policy_rate=20).ticks_per_policy == 50
    with pytest.raises(ValueError):
        ControlSettings(policy_rate=0)
    with pytest.raises(ValueError):
        ControlSettings(max_action_age_ms=float("nan"))


def test_gate_accepts_only_fresh_answers_to_published_observations():
    gate = ActionGate(max_age_ns=100_000_000)
    gate.new_episode(2)
    gate.publish(7, 1_000)
    gate.publish(8, 2_000)
    assert gate.offer(_action(seq=9, t_obs=3_000), 5_000) is None  # never published
    assert gate.offer(_action(seq=7, t_obs=999), 5_000) is None  # timestamp does not match
    assert gate.offer(_action(seq=7, t_obs=1_000, episode=1), 5_000) is None
    assert gate.offer(_action(seq=8, t_obs=2_000), 2_000 + 200_000_000) is None  # too old
    assert gate.offer(_action(seq=8, t_obs=2_000), 10_000) is not None
    assert gate.offer(_action(seq=7, t_obs=1_000), 10_000) is None  # older than the applied
    assert gate.offer(b"junk", 10_000) is None
    assert gate.dropped == {"unknown_seq": 2, "wrong_episode": 1, "stale": 1,
                            "out_of_order": 1, "truncated": 1}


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

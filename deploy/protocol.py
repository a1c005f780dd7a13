"""Wire protocol between the 1 kHz control process and the policy server (Zenoh, binary).

Key expressions (``PREFIX`` defaults to ``passive_rl/deploy``; both processes take ``--prefix``):

=============================  ===========  ==============  ===================================
key expression                 publisher    subscriber      payload
=============================  ===========  ==============  ===================================
``PREFIX/obs``                 control      serve           observation message (below)
``PREFIX/action``              serve        control         action message (below)
``PREFIX/policy/info``         --           --              queryable of ``serve``: JSON reply
``PREFIX/control/info``        --           --              queryable of ``control``: counters
=============================  ===========  ==============  ===================================

Transport: Zenoh peers over ``tcp/127.0.0.1:<port>`` (default port 7447), multicast scouting
off, no router. ``serve`` *listens* on the endpoint, ``control`` *connects* to it (it retries
in the background, so either can start first; the controller holds until actions arrive).

Both messages are little-endian, fixed size, with this common 32-byte header::

    offset size type    field
    0      4    bytes   magic       b"PRLO" (observation) or b"PRLA" (action)
    4      2    u16     version     PROTOCOL_VERSION (= 1)
    6      2    u16     flags       action: bit 0 = recovery policy engaged; observation: 0
    8      8    u64     seq         observation sequence number (set by control, echoed)
    16     8    i64     t_obs_ns    control's CLOCK_MONOTONIC at the observation (echoed)
    24     4    u32     episode     control's episode index (echoed)
    28     2    u16     n           number of float32 values in the body
    30     2    u16     reserved    0

Observation (``OBS_SIZE`` = 32 + 9*4 = 68 bytes): header, then ``n = 9`` float32: the F/T
wrench ``fx fy fz [N] tx ty tz [Nm]`` (world frame, bias removed) and the tool tip
``px py pz [m]`` (world), i.e. ``PassiveMaze-v0``'s observation.

Action (``ACTION_SIZE`` = 64 + 4*4 = 80 bytes): header, then::

    32     8    i64     t_recv_ns       server's CLOCK_MONOTONIC when the observation arrived
    40     8    i64     t_send_ns       server's CLOCK_MONOTONIC when the action was sent
    48     8    u64     policy_version  Agent.version of the weights that acted
    56     4    f32     risk            Q_risk of the task policy's proposal
    60     4    u32     reserved        0
    64     16   f32[4]  action          normalised [-1, 1]^4 -> dp_x, dp_y, k1, k2
                                        (maze.wrappers.to_physical maps it to m, N/m)

The action's age is measured by the controller on its own clock from the echoed ``t_obs_ns``
(no clock synchronisation between the machines is needed); ``t_recv_ns``/``t_send_ns`` are
the server's and only meaningful as a difference (inference time).

A receiver rejects, with one of :data:`DROP_REASONS`, a payload that is larger than
``MAX_PAYLOAD`` or than its message (``oversized``), shorter (``truncated``), of another magic
(``bad_magic``) or version (``bad_version``), of an unexpected ``n`` (``bad_shape``), or with a
NaN/inf value (``non_finite``). Finite action values outside [-1, 1] are clipped, as the env
clips physical actions. The controller adds its own reasons (see ``deploy.controller``):
``unknown_seq`` (answers no observation it published), ``wrong_episode``, ``out_of_order``,
``stale`` (older than ``--max-action-age-ms`` on arrival).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

PROTOCOL_VERSION = 1
DEFAULT_PREFIX = "passive_rl/deploy"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"

OBS_MAGIC = b"PRLO"
ACTION_MAGIC = b"PRLA"
OBS_DIM = 9
ACT_DIM = 4
FLAG_RECOVERY = 1

_HEADER = struct.Struct("<4sHHQqIHH")
_ACTION_EXTRA = struct.Struct("<qqQfI")
HEADER_SIZE = _HEADER.size  # 32
ACTION_HEADER_SIZE = HEADER_SIZE + _ACTION_EXTRA.size  # 64
OBS_SIZE = HEADER_SIZE + 4 * OBS_DIM  # 68
ACTION_SIZE = ACTION_HEADER_SIZE + 4 * ACT_DIM  # 80
#: Anything longer is dropped before it is parsed.
MAX_PAYLOAD = 1024

#: Reasons a payload is rejected by :func:`decode_observation` / :func:`decode_action`.
DROP_REASONS = ("oversized", "truncated", "bad_magic", "bad_version", "bad_shape", "non_finite")

_U64 = (1 << 64) - 1
_U32 = (1 << 32) - 1


def keys(prefix: str = DEFAULT_PREFIX) -> dict[str, str]:
    """The key expressions under ``prefix``: ``obs``, ``action``, ``info``, ``control_info``."""
    prefix = prefix.strip("/")
    if not prefix or any(c in prefix for c in "*$?#"):
        raise ValueError(f"prefix={prefix!r} must be a non-empty key expression without wildcards")
    return {"obs": f"{prefix}/obs", "action": f"{prefix}/action", "info": f"{prefix}/policy/info",
            "control_info": f"{prefix}/control/info"}


class ProtocolError(ValueError):
    """A payload that must be dropped; ``reason`` is one of :data:`DROP_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Observation:
    seq: int
    t_obs_ns: int
    episode: int
    obs: np.ndarray  # (9,) float32


@dataclass(frozen=True)
class Action:
    seq: int
    t_obs_ns: int
    episode: int
    t_recv_ns: int
    t_send_ns: int
    policy_version: int
    risk: float
    recovery: bool
    action: np.ndarray  # (4,) float64, normalised, clipped to [-1, 1]


def _check_ids(seq: int, t_obs_ns: int, episode: int) -> None:
    if not 0 <= seq <= _U64:
        raise ValueError(f"seq={seq} must fit in u64")
    if not -(1 << 63) <= t_obs_ns < (1 << 63):
        raise ValueError(f"t_obs_ns={t_obs_ns} must fit in i64")
    if not 0 <= episode <= _U32:
        raise ValueError(f"episode={episode} must fit in u32")


def encode_observation(seq: int, t_obs_ns: int, episode: int, obs: np.ndarray) -> bytes:
    o = np.asarray(obs, dtype="<f4").reshape(-1)
    if o.shape != (OBS_DIM,):
        raise ValueError(f"obs has shape {np.shape(obs)}, expected ({OBS_DIM},)")
    _check_ids(seq, t_obs_ns, episode)
    head = _HEADER.pack(OBS_MAGIC, PROTOCOL_VERSION, 0, seq, t_obs_ns, episode, OBS_DIM, 0)
    return head + o.tobytes()


def encode_action(
    obs: Observation | tuple[int, int, int],
    action: np.ndarray,
    *,
    t_recv_ns: int,
    t_send_ns: int,
    policy_version: int,
    risk: float = 0.0,
    recovery: bool = False,
) -> bytes:
    """Action answering ``obs`` (an :class:`Observation` or ``(seq, t_obs_ns, episode)``)."""
    seq, t_obs_ns, episode = (
        (obs.seq, obs.t_obs_ns, obs.episode) if isinstance(obs, Observation) else obs
    )
    a = np.asarray(action, dtype="<f4").reshape(-1)
    if a.shape != (ACT_DIM,):
        raise ValueError(f"action has shape {np.shape(action)}, expected ({ACT_DIM},)")
    _check_ids(seq, t_obs_ns, episode)
    flags = FLAG_RECOVERY if recovery else 0
    head = _HEADER.pack(ACTION_MAGIC, PROTOCOL_VERSION, flags, seq, t_obs_ns, episode, ACT_DIM, 0)
    extra = _ACTION_EXTRA.pack(t_recv_ns, t_send_ns, policy_version & _U64, float(risk), 0)
    return head + extra + a.tobytes()


def _parse(payload: bytes | bytearray | memoryview, magic: bytes, head_size: int, n_want: int):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_shape", f"payload of type {type(payload).__name__}")
    buf = bytes(payload)
    size = head_size + 4 * n_want
    if len(buf) > MAX_PAYLOAD:
        raise ProtocolError("oversized", f"{len(buf)} bytes > MAX_PAYLOAD={MAX_PAYLOAD}")
    if len(buf) < 6:
        raise ProtocolError("truncated", f"{len(buf)} bytes, no header")
    if buf[:4] != magic:
        raise ProtocolError("bad_magic", f"magic {buf[:4]!r}, expected {magic!r}")
    version = int.from_bytes(buf[4:6], "little")
    if version != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"version {version}, this code reads {PROTOCOL_VERSION}")
    if len(buf) < head_size:
        raise ProtocolError("truncated", f"{len(buf)} bytes < header {head_size}")
    fields = _HEADER.unpack_from(buf, 0)
    n = fields[6]
    if n != n_want:
        raise ProtocolError("bad_shape", f"n={n} values, expected {n_want}")
    if len(buf) < size:
        raise ProtocolError("truncated", f"{len(buf)} bytes < {size}")
    if len(buf) > size:
        raise ProtocolError("oversized", f"{len(buf)} bytes > {size}")
    values = np.frombuffer(buf, dtype="<f4", count=n_want, offset=head_size)
    if not np.all(np.isfinite(values)):
        raise ProtocolError("non_finite", f"values {values.tolist()} contain NaN or inf")
    return buf, fields, values


def decode_observation(payload: bytes | bytearray | memoryview) -> Observation:
    """Parse an observation; raises :class:`ProtocolError` for anything not to be used."""
    _, (_, _, _, seq, t_obs, episode, _, _), values = _parse(
        payload, OBS_MAGIC, HEADER_SIZE, OBS_DIM
    )
    return Observation(seq, t_obs, episode, values.astype(np.float32))


def decode_action(payload: bytes | bytearray | memoryview) -> Action:
    """Parse an action; raises :class:`ProtocolError` for anything not to be applied."""
    buf, (_, _, flags, seq, t_obs, episode, _, _), values = _parse(
        payload, ACTION_MAGIC, ACTION_HEADER_SIZE, ACT_DIM
    )
    t_recv, t_send, version, risk, _ = _ACTION_EXTRA.unpack_from(buf, HEADER_SIZE)
    if not math.isfinite(risk):
        raise ProtocolError("non_finite", f"risk={risk}")
    action = np.clip(values.astype(np.float64), -1.0, 1.0)
    return Action(seq, t_obs, episode, t_recv, t_send, version, float(risk),
                  bool(flags & FLAG_RECOVERY), action)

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
off, no router (``deploy.transport``). ``serve`` *listens* on the endpoint, ``control``
*connects* to it (it retries in the background, so either can start first; the controller holds
until actions arrive).

Both messages are little-endian, fixed size, with this common 48-byte header::

    offset size type    field
    0      4    bytes   magic       b"PRLO" (observation) or b"PRLA" (action)
    4      2    u16     version     PROTOCOL_VERSION (= 2)
    6      2    u16     flags       action: bit 0 = recovery policy engaged; observation: 0
    8      8    u64     seq         observation sequence number (set by control, echoed)
    16     8    i64     t_obs_ns    control's CLOCK_MONOTONIC at the observation (echoed)
    24     4    u32     episode     control's episode index (echoed)
    28     2    u16     n           number of float32 values in the body
    30     2    u16     reserved    0
    32     8    u64     stream      random id of the control run (set by control, echoed)
    40     8    bytes   key_id      id of the signing key (deploy.auth.key_id); 0 = unsigned

and a 32-byte trailer, ``mac`` = HMAC-SHA256(key, ``"passive-rl/2\\0" PREFIX "\\0"`` + every
byte before the trailer). The MAC covers the header (so the echoed ids, the flags and the key
id cannot be altered) and binds the message to its deployment's prefix; the magic tells an
observation from an action, so one can never pass for the other. A sender without a key
(``--insecure-no-auth``) writes key id 0 and a zero MAC.

Observation (``OBS_SIZE`` = 48 + 9*4 + 32 = 116 bytes): header, ``n = 9`` float32: the F/T
wrench ``fx fy fz [N] tx ty tz [Nm]`` (world frame, bias removed) and the tool tip
``px py pz [m]`` (world), i.e. ``PassiveMaze-v0``'s observation; the MAC.

Action (``ACTION_SIZE`` = 80 + 4*4 + 32 = 128 bytes): header, then::

    48     8    i64     t_recv_ns       server's CLOCK_MONOTONIC when the observation arrived
    56     8    i64     t_send_ns       server's CLOCK_MONOTONIC when the action was sent
    64     8    u64     policy_version  Agent.version of the weights that acted
    72     4    f32     risk            Q_risk of the task policy's proposal
    76     4    u32     reserved        0
    80     16   f32[4]  action          normalised [-1, 1]^4 -> dp_x, dp_y, k1, k2
                                        (maze.wrappers.to_physical maps it to m, N/m)
    96     32   bytes   mac

The action's age is measured by the controller on its own clock from the echoed ``t_obs_ns``
(no clock synchronisation between the machines is needed); ``t_recv_ns``/``t_send_ns`` are
the server's and only meaningful as a difference (inference time).

A receiver with the key rejects, with one of :data:`DROP_REASONS`, a payload that is larger
than ``MAX_PAYLOAD`` or than its message (``oversized``; the size is checked before anything
is copied or parsed), shorter (``truncated``), of another magic (``bad_magic``) or version
(``bad_version``), unsigned (``unauthenticated``), signed with another key (``wrong_key``),
with a MAC that does not verify (``bad_mac``), of an unexpected ``n`` (``bad_shape``), or with
a NaN/inf value (``non_finite``). The MAC is checked before the body is read, so a forged
payload costs one HMAC. Finite action values outside [-1, 1] are clipped, as the env clips
physical actions.

Replay: the MAC proves who wrote a message, not that it is new, so each receiver also keeps
order. The controller accepts an action only for an observation of its own run (``stream``),
published recently (``seq`` and ``t_obs_ns`` match), of the current episode, for a ``seq``
above the last accepted one, and not older than ``--max-action-age-ms``; a second copy of an
accepted action is ``replay``. The server answers an observation only if its ``(episode, seq)``
is above the last one it took from the same ``stream`` (else ``replay``). The controller's
other reasons (``deploy.controller``): ``unknown_seq``, ``wrong_episode``, ``out_of_order``,
``stale``.
"""

from __future__ import annotations

import hmac
import math
import os
import struct
from dataclasses import dataclass

import numpy as np

from deploy.auth import KEY_ID_SIZE, Credentials, load_key

PROTOCOL_VERSION = 2
DEFAULT_PREFIX = "passive_rl/deploy"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"

OBS_MAGIC = b"PRLO"
ACTION_MAGIC = b"PRLA"
OBS_DIM = 9
ACT_DIM = 4
FLAG_RECOVERY = 1
MAC_SIZE = 32

_HEADER = struct.Struct(f"<4sHHQqIHHQ{KEY_ID_SIZE}s")
_ACTION_EXTRA = struct.Struct("<qqQfI")
HEADER_SIZE = _HEADER.size  # 48
KEY_ID_OFFSET = HEADER_SIZE - KEY_ID_SIZE  # 40
ACTION_HEADER_SIZE = HEADER_SIZE + _ACTION_EXTRA.size  # 80
OBS_SIZE = HEADER_SIZE + 4 * OBS_DIM + MAC_SIZE  # 116
ACTION_SIZE = ACTION_HEADER_SIZE + 4 * ACT_DIM + MAC_SIZE  # 128
#: Anything longer is dropped before it is copied or parsed.
MAX_PAYLOAD = 1024

#: Reasons a payload is rejected by :func:`decode_observation` / :func:`decode_action`.
DROP_REASONS = (
    "oversized",
    "truncated",
    "bad_magic",
    "bad_version",
    "unauthenticated",
    "wrong_key",
    "bad_mac",
    "bad_shape",
    "non_finite",
)
#: The reasons that mean "not written by a holder of this deployment's key".
AUTH_REASONS = ("unauthenticated", "wrong_key", "bad_mac")

_U64 = (1 << 64) - 1
_U32 = (1 << 32) - 1
_NO_KEY = bytes(KEY_ID_SIZE)
_NO_MAC = bytes(MAC_SIZE)


def keys(prefix: str = DEFAULT_PREFIX) -> dict[str, str]:
    """The key expressions under ``prefix``: ``obs``, ``action``, ``info``, ``control_info``."""
    prefix = prefix.strip("/")
    if not prefix or any(c in prefix for c in "*$?#"):
        raise ValueError(f"prefix={prefix!r} must be a non-empty key expression without wildcards")
    return {
        "obs": f"{prefix}/obs",
        "action": f"{prefix}/action",
        "info": f"{prefix}/policy/info",
        "control_info": f"{prefix}/control/info",
    }


class ProtocolError(ValueError):
    """A payload that must be dropped; ``reason`` is one of :data:`DROP_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        # Copies and pickles rebuild it from both arguments (the default passes the message).
        return (type(self), (self.reason, self.detail))


class MessageAuth:
    """Signs outgoing and verifies incoming messages of one deployment (key and prefix).

    ``credentials=None`` is the insecure mode: messages go out unsigned (key id 0) and
    incoming ones are not verified, whoever wrote them.
    """

    def __init__(self, credentials: Credentials | None, prefix: str = DEFAULT_PREFIX) -> None:
        self.credentials = credentials
        self.prefix = prefix.strip("/")
        self._context = b"passive-rl/%d\0" % PROTOCOL_VERSION + self.prefix.encode() + b"\0"
        self._key = None if credentials is None else credentials.key
        self.key_id = _NO_KEY if credentials is None else credentials.id

    @property
    def enabled(self) -> bool:
        return self._key is not None

    def __repr__(self) -> str:
        kid = self.key_id.hex() if self.enabled else "none"
        return f"MessageAuth(key_id={kid}, prefix={self.prefix!r})"

    def mac(self, signed: bytes) -> bytes:
        """The trailer for ``signed`` (every byte before it)."""
        if self._key is None:
            return _NO_MAC
        return hmac.digest(self._key, self._context + signed, "sha256")

    def verify(self, buf: bytes) -> None:
        """Raise :class:`ProtocolError` unless ``buf`` (a whole message) is signed with our key."""
        if self._key is None:
            return
        kid = buf[KEY_ID_OFFSET:HEADER_SIZE]
        if kid == _NO_KEY:
            raise ProtocolError("unauthenticated", "unsigned message (key id 0)")
        if kid != self.key_id:
            raise ProtocolError("wrong_key", f"key id {kid.hex()}, expected {self.key_id.hex()}")
        want = hmac.digest(self._key, self._context + buf[:-MAC_SIZE], "sha256")
        if not hmac.compare_digest(want, buf[-MAC_SIZE:]):
            raise ProtocolError("bad_mac", "the MAC does not verify")


#: Unsigned messages, unverified reading: the default of the encoders and decoders.
NO_AUTH = MessageAuth(None)


@dataclass(frozen=True)
class Observation:
    seq: int
    t_obs_ns: int
    episode: int
    obs: np.ndarray  # (9,) float32
    stream: int = 0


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
    stream: int = 0


def _check_ids(seq: int, t_obs_ns: int, episode: int, stream: int) -> None:
    if not 0 <= seq <= _U64:
        raise ValueError(f"seq={seq} must fit in u64")
    if not -(1 << 63) <= t_obs_ns < (1 << 63):
        raise ValueError(f"t_obs_ns={t_obs_ns} must fit in i64")
    if not 0 <= episode <= _U32:
        raise ValueError(f"episode={episode} must fit in u32")
    if not 0 <= stream <= _U64:
        raise ValueError(f"stream={stream} must fit in u64")


def encode_observation(
    seq: int,
    t_obs_ns: int,
    episode: int,
    obs: np.ndarray,
    *,
    stream: int = 0,
    auth: MessageAuth = NO_AUTH,
) -> bytes:
    o = np.asarray(obs, dtype="<f4").reshape(-1)
    if o.shape != (OBS_DIM,):
        raise ValueError(f"obs has shape {np.shape(obs)}, expected ({OBS_DIM},)")
    _check_ids(seq, t_obs_ns, episode, stream)
    head = _HEADER.pack(
        OBS_MAGIC, PROTOCOL_VERSION, 0, seq, t_obs_ns, episode, OBS_DIM, 0, stream, auth.key_id
    )
    signed = head + o.tobytes()
    return signed + auth.mac(signed)


def encode_action(
    obs: Observation | tuple[int, ...],
    action: np.ndarray,
    *,
    t_recv_ns: int,
    t_send_ns: int,
    policy_version: int,
    risk: float = 0.0,
    recovery: bool = False,
    auth: MessageAuth = NO_AUTH,
) -> bytes:
    """Action answering ``obs``: an :class:`Observation` or ``(seq, t_obs_ns, episode[,
    stream])``."""
    if isinstance(obs, Observation):
        seq, t_obs_ns, episode, stream = obs.seq, obs.t_obs_ns, obs.episode, obs.stream
    else:
        seq, t_obs_ns, episode, *rest = obs
        stream = rest[0] if rest else 0
    a = np.asarray(action, dtype="<f4").reshape(-1)
    if a.shape != (ACT_DIM,):
        raise ValueError(f"action has shape {np.shape(action)}, expected ({ACT_DIM},)")
    _check_ids(seq, t_obs_ns, episode, stream)
    flags = FLAG_RECOVERY if recovery else 0
    head = _HEADER.pack(
        ACTION_MAGIC,
        PROTOCOL_VERSION,
        flags,
        seq,
        t_obs_ns,
        episode,
        ACT_DIM,
        0,
        stream,
        auth.key_id,
    )
    extra = _ACTION_EXTRA.pack(t_recv_ns, t_send_ns, policy_version & _U64, float(risk), 0)
    signed = head + extra + a.tobytes()
    return signed + auth.mac(signed)


def check_size(n_bytes: int) -> None:
    """``oversized`` before anything is copied: the receivers call it with ``len(payload)``."""
    if n_bytes > MAX_PAYLOAD:
        raise ProtocolError("oversized", f"{n_bytes} bytes > MAX_PAYLOAD={MAX_PAYLOAD}")


def _parse(
    payload: bytes | bytearray | memoryview,
    magic: bytes,
    head_size: int,
    n_want: int,
    auth: MessageAuth,
):
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_shape", f"payload of type {type(payload).__name__}")
    check_size(len(payload))
    buf = bytes(payload)
    size = head_size + 4 * n_want + MAC_SIZE
    if len(buf) < 6:
        raise ProtocolError("truncated", f"{len(buf)} bytes, no header")
    if buf[:4] != magic:
        raise ProtocolError("bad_magic", f"magic {buf[:4]!r}, expected {magic!r}")
    version = int.from_bytes(buf[4:6], "little")
    if version != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"version {version}, this code reads {PROTOCOL_VERSION}")
    if len(buf) < size:
        raise ProtocolError("truncated", f"{len(buf)} bytes < {size}")
    if len(buf) > size:
        raise ProtocolError("oversized", f"{len(buf)} bytes > {size}")
    auth.verify(buf)  # before the body is looked at: a forgery costs one HMAC
    fields = _HEADER.unpack_from(buf, 0)
    n = fields[6]
    if n != n_want:
        raise ProtocolError("bad_shape", f"n={n} values, expected {n_want}")
    values = np.frombuffer(buf, dtype="<f4", count=n_want, offset=head_size)
    if not np.all(np.isfinite(values)):
        raise ProtocolError("non_finite", f"values {values.tolist()} contain NaN or inf")
    return buf, fields, values


def decode_observation(
    payload: bytes | bytearray | memoryview, auth: MessageAuth = NO_AUTH
) -> Observation:
    """Parse an observation; raises :class:`ProtocolError` for anything not to be used."""
    _, (_, _, _, seq, t_obs, episode, _, _, stream, _), values = _parse(
        payload, OBS_MAGIC, HEADER_SIZE, OBS_DIM, auth
    )
    return Observation(seq, t_obs, episode, values.astype(np.float32), stream)


def decode_action(payload: bytes | bytearray | memoryview, auth: MessageAuth = NO_AUTH) -> Action:
    """Parse an action; raises :class:`ProtocolError` for anything not to be applied."""
    buf, (_, _, flags, seq, t_obs, episode, _, _, stream, _), values = _parse(
        payload, ACTION_MAGIC, ACTION_HEADER_SIZE, ACT_DIM, auth
    )
    t_recv, t_send, version, risk, _ = _ACTION_EXTRA.unpack_from(buf, HEADER_SIZE)
    if not math.isfinite(risk):
        raise ProtocolError("non_finite", f"risk={risk}")
    action = np.clip(values.astype(np.float64), -1.0, 1.0)
    return Action(
        seq,
        t_obs,
        episode,
        t_recv,
        t_send,
        version,
        float(risk),
        bool(flags & FLAG_RECOVERY),
        action,
        stream,
    )


def load_message_auth(
    key: str | os.PathLike[str] | None, insecure_no_auth: bool, prefix: str | None = None
) -> MessageAuth:
    """``--key FILE`` / ``--insecure-no-auth`` as a :class:`MessageAuth` for the
    key expressions under ``prefix`` (default: the protocol's); ValueError when neither or both
    is given, or the key file is refused (:func:`deploy.auth.load_key`)."""
    if key is not None and insecure_no_auth:
        raise ValueError("--key and --insecure-no-auth exclude each other")
    if key is None and not insecure_no_auth:
        raise ValueError(
            "--key FILE is required: every observation and action is signed with "
            "the deployment key (make one with: passive-rl deploy keygen --out "
            "deploy.key); --insecure-no-auth runs without, for experiments only"
        )
    return MessageAuth(None if key is None else load_key(key), prefix or DEFAULT_PREFIX)

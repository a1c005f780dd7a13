"""The deployment's shared key: making it, storing it, loading it (``passive-rl deploy keygen``).

A key is 32 random bytes, stored as 64 hexadecimal characters and a newline in a file that
only its owner may read or write (mode 0600). ``serve`` and ``control`` load the same key
(``--key FILE``) and sign every observation and action with HMAC-SHA256 under it (see
``deploy.protocol``). The key id (the first 8 bytes of a SHA-256 of the key, printed as 16 hex
digits) travels in every message, so that two machines can be checked to hold the same key
without showing it. :func:`deploy.protocol.load_message_auth` turns ``--key FILE`` /
``--insecure-no-auth`` into the signer and verifier the processes use.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import sys
from dataclasses import dataclass, field
from pathlib import Path

KEY_SIZE = 32
KEY_ID_SIZE = 8
_KEY_ID_DOMAIN = b"passive-rl deploy key id\0"


def key_id(key: bytes) -> bytes:
    """The 8-byte id of ``key`` (never 0, which marks an unauthenticated message)."""
    kid = hashlib.sha256(_KEY_ID_DOMAIN + key).digest()[:KEY_ID_SIZE]
    return kid if any(kid) else b"\0" * (KEY_ID_SIZE - 1) + b"\1"


@dataclass(frozen=True)
class Credentials:
    """A deployment key and its id. ``repr`` never shows the key."""

    key: bytes = field(repr=False)
    id: bytes = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes) or len(self.key) != KEY_SIZE:
            raise ValueError(f"a deployment key is {KEY_SIZE} bytes")
        object.__setattr__(self, "id", key_id(self.key))

    @property
    def id_hex(self) -> str:
        return self.id.hex()

    @classmethod
    def generate(cls) -> Credentials:
        return cls(secrets.token_bytes(KEY_SIZE))


def write_key(path: str | os.PathLike[str]) -> Credentials:
    """A new key written to ``path`` with mode 0600; ValueError if ``path`` already exists.

    The file is created exclusively (``O_EXCL``, no symlink followed), so an existing key is
    never overwritten and no other process can slip a file in between the check and the write.
    """
    path = Path(path)
    creds = Credentials.generate()
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise ValueError(f"{path} exists: refusing to overwrite a key (remove it first)") from None
    except OSError as e:
        raise ValueError(f"cannot create {path}: {e.strerror}") from None
    try:
        os.fchmod(fd, 0o600)  # the umask may only have narrowed it; make it exact
        os.write(fd, (creds.key.hex() + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    return creds


def load_key(path: str | os.PathLike[str]) -> Credentials:
    """The key in ``path``; ValueError if the file is missing, not a regular file, open to
    group or others (any of mode 0077), or not 64 hex digits."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise ValueError(f"cannot read key file {path}: {e.strerror}") from None
    try:
        st = os.fstat(fd)  # of the file actually opened, not of whatever the name points to now
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"key file {path} is not a regular file")
        if st.st_mode & 0o077:
            raise ValueError(
                f"key file {path} has mode {stat.S_IMODE(st.st_mode):04o}: group or others may "
                f"access it; refusing to use it (chmod 600 {path}, and consider the key leaked)"
            )
        raw = os.read(fd, 4 * KEY_SIZE + 16)
    finally:
        os.close(fd)
    text = raw.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_SIZE:
        raise ValueError(
            f"key file {path} does not hold {2 * KEY_SIZE} hex digits "
            "(make one with: passive-rl deploy keygen --out FILE)"
        )
    return Credentials(key)


INSECURE_WARNING = (
    "WARNING: --insecure-no-auth: {what} are not authenticated. Any peer that reaches this "
    "process's Zenoh endpoints can {harm}. Use it for experiments on a trusted machine only; "
    "deployments use --key FILE (passive-rl deploy keygen)."
)


def warn_insecure(what: str, harm: str) -> None:
    """The start-up warning of a run without authentication, on stderr, between two lines of
    ``!`` so that it stands out in a log."""
    line = INSECURE_WARNING.format(what=what, harm=harm)
    bar = "!" * min(100, len(line))
    print(f"{bar}\n{line}\n{bar}", file=sys.stderr, flush=True)

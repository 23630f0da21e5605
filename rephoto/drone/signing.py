"""MAVLink 2 message signing: the shared 32-byte key and how a link signs and checks with it.

The key comes from a file (``--signing-key-file PATH``: 64 hex digits or 32 raw bytes) or the environment
(``REPHOTO_MAVLINK_KEY``: 64 hex digits, or ``REPHOTO_MAVLINK_KEY_FILE``: a path), never from a mission file.
With a key, a link signs every packet it sends and drops every packet that is unsigned or signed with another
key (pymavlink's signing with an ``allow_unsigned_callback`` that refuses everything).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rephoto.errors import ConfigError

KEY_ENV = "REPHOTO_MAVLINK_KEY"
KEY_FILE_ENV = "REPHOTO_MAVLINK_KEY_FILE"
KEY_BYTES = 32
_EPOCH_2015 = 1420070400  # MAVLink signing timestamps count 10 µs units from 2015-01-01


def parse_key(data: bytes, where: str) -> bytes:
    """32 raw bytes, or 64 hex digits (surrounding whitespace ignored); ConfigError naming ``where`` otherwise."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise ConfigError(f"{where}: a MAVLink signing key is {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits")
    return key


def load_key(path: str | os.PathLike[str] | None = None, env: Mapping[str, str] | None = None) -> bytes | None:
    """The signing key from ``path``, else from ``REPHOTO_MAVLINK_KEY`` / ``REPHOTO_MAVLINK_KEY_FILE``;
    None when none is given (signing off)."""
    env = os.environ if env is None else env
    if path is None and env.get(KEY_ENV):
        return parse_key(env[KEY_ENV].encode(), KEY_ENV)
    if path is None:
        path = env.get(KEY_FILE_ENV) or None
    if path is None:
        return None
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"signing key file {path}: {e.strerror or e}") from e
    return parse_key(data, f"signing key file {path}")


def _timestamp() -> int:
    return int(max(0.0, time.time() - _EPOCH_2015) * 100_000)


def _refuse_unsigned(_mav: Any, _msg_id: int) -> bool:
    return False


def sign(mav: Any, key: bytes, link_id: int = 0) -> None:
    """Make the pymavlink ``MAVLink`` object ``mav`` sign what it sends and refuse what is not signed with ``key``."""
    s = mav.signing
    s.secret_key = bytes(key)
    s.link_id = link_id
    s.sign_outgoing = True
    s.timestamp = _timestamp()
    s.allow_unsigned_callback = _refuse_unsigned


def verify(mav: Any, key: bytes) -> None:
    """A parser that accepts only packets signed with ``key``."""
    s = mav.signing
    s.secret_key = bytes(key)
    s.sign_outgoing = False
    s.allow_unsigned_callback = _refuse_unsigned


def setup_connection(conn: Any, key: bytes) -> None:
    """Signing on a ``mavutil`` connection (the ground station's end)."""
    conn.setup_signing(bytes(key), sign_outgoing=True, allow_unsigned_callback=_refuse_unsigned)

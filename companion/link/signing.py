"""MAVLink 2 message signing: the key file and the signing clock."""

from __future__ import annotations

import hashlib
import string
import time
from pathlib import Path

# signing timestamps count 10 us units since 2015-01-01 00:00:00 UTC (MAVLink 2 signing spec)
_SIGNING_EPOCH_UNIX_S = 1420070400


def load_signing_key(path: Path) -> bytes:
    """The 32-byte secret key from a key file.

    Accepted: 32 raw bytes; 64 hex digits; otherwise the file's text (stripped) is a
    passphrase and the key is its SHA-256, as MAVProxy's ``signing setup PASSPHRASE``.
    """
    raw = path.read_bytes()
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="strict").strip()
    if len(text) == 64 and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


def signing_timestamp_now() -> int:
    """Current signing timestamp (wall clock: a peer accepts a new stream only near its own time)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)

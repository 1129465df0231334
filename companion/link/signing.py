"""MAVLink 2 message signing: a key file, signed outgoing frames, and incoming frames verified before
their timestamp is trusted.

A signed MAVLink 2 frame has bit 0 of ``incompat_flags`` set and ends with 13 bytes: ``link_id`` (1),
``timestamp`` (6, little-endian, in 10 us units since 2015-01-01 00:00 UTC) and ``signature`` (6),
the first six bytes of ``SHA-256(secret_key + frame[:-6])`` (MAVLink signing specification).

Incoming frames: the signature is checked first, in constant time; only a verified frame may move its
stream's timestamp. pymavlink's own check records the stream timestamp before it checks the
signature, so one forged frame with a huge timestamp locks out every genuine frame after it; that
check is not used. A stream is (link_id, sysid, compid). A verified frame is accepted when its
timestamp is newer than the stream's last; a new stream's first frame when its timestamp is at most
one minute behind our clock, the larger of the wall clock and every verified timestamp (the
specification's rule against replayed recordings).

Keys are 32 bytes. ``key_from_passphrase`` gives the SHA-256 of a passphrase, as MAVProxy's and
Mission Planner's ``signing setup`` do, so the same key can be set on the autopilot from them.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time
from pathlib import Path

from companion.config_tables import ConfigError

KEY_BYTES = 32
SIGNATURE_BYTES = 13  # link_id, timestamp, signature
_EPOCH_2015_S = 1_420_070_400
NEW_STREAM_WINDOW = 60 * 100_000  # one minute in 10 us units
INCOMPAT_SIGNED = 0x01


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 00:00:00 UTC."""
    return max(int((unix_s - _EPOCH_2015_S) * 100_000), 0)


def key_from_passphrase(passphrase: str) -> bytes:
    return hashlib.sha256(passphrase.encode()).digest()


def new_key(passphrase: str | None = None) -> bytes:
    """A signing key: SHA-256 of ``passphrase`` when one is given (as MAVProxy derives it), else random."""
    if passphrase:
        return key_from_passphrase(passphrase)
    import secrets

    return secrets.token_bytes(KEY_BYTES)


def load_key(path: str | Path) -> bytes:
    """The 32-byte key of a file only its owner may read (mode 0600 or stricter), or a ConfigError.

    Environment variables in the path are expanded: under systemd, ``LoadCredential=`` hands the
    service its key as ``$CREDENTIALS_DIRECTORY/mavlink.key`` (mode 0400, the service's own user)."""
    path = Path(os.path.expandvars(str(path)))
    try:
        info = path.stat()
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the signing key: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(f"{path}: the signing key must be a regular file")
    if info.st_mode & 0o077:
        raise ConfigError(f"{path}: the signing key is readable by others (mode {stat.S_IMODE(info.st_mode):04o}); "
                          f"chmod 600 {path}")
    if len(data) != KEY_BYTES:
        raise ConfigError(f"{path}: a signing key is {KEY_BYTES} bytes, this file has {len(data)} "
                          f"(make one with `companion signing keygen`)")
    return data


def write_key(path: str | Path, key: bytes) -> None:
    """Write a key file with mode 0600 from its creation (never readable by others, even briefly)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key is {KEY_BYTES} bytes")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key)


def enable_outgoing(mav, key: bytes, link_id: int = 0, unix_s: float | None = None) -> None:
    """Sign every frame a pymavlink ``MAVLink`` object packs from now on. Its timestamp then advances by one
    per frame only: the sender keeps it on the clock with ``advance_outgoing`` before each frame."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp(time.time() if unix_s is None else unix_s)


def advance_outgoing(mav, unix_s: float) -> None:
    """The outgoing signing timestamp brought up to the clock, never back (the MAVLink signing spec: the
    timestamp is the time, 10 us units since 2015, and strictly increasing per stream). pymavlink adds one
    per frame only, so an hour later it was an hour behind, and a rebooted autopilot, which accepts a new
    stream only within a minute of its own time (NEW_STREAM_WINDOW), dropped every signed frame from us
    (issue 25, point 6)."""
    signing = mav.signing
    if signing.sign_outgoing:
        now = signing_timestamp(unix_s)
        if now > signing.timestamp:
            signing.timestamp = now


class SignatureVerifier:
    """Checks incoming frames; ``check`` returns None for an accepted frame, else the reason."""

    def __init__(self, key: bytes, clock_s=time.time):
        self._key = bytes(key)
        self._clock_s = clock_s
        self.streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0

    def check(self, frame: bytes, sysid: int, compid: int) -> str | None:
        if len(frame) < 12 + SIGNATURE_BYTES or frame[0] != 0xFD or not frame[2] & INCOMPAT_SIGNED:
            return "unsigned"
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        link_id = frame[-SIGNATURE_BYTES]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is None:
            now = max(signing_timestamp(self._clock_s()), self._newest)
            if timestamp + NEW_STREAM_WINDOW < now:
                return "stale_timestamp"
        elif timestamp <= last:
            return "replayed_timestamp"
        self.streams[stream] = timestamp
        self._newest = max(self._newest, timestamp)
        return None

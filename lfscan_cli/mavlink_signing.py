"""MAVLink 2 message signing as ArduPilot, pymavlink and MAVProxy do it, on raw frames.

The key is 32 bytes. MAVProxy's `signing setup PASSPHRASE` (and `signing key PASSPHRASE`) uses
sha256(PASSPHRASE) as the key, so `key_from_passphrase` gives the same key and an lfscan link can talk
to a vehicle that MAVProxy set up, and the other way round.

Where the key comes from (`resolve_key`): an explicit key file, else the environment variable
LFSCAN_SIGNING_KEY, else no signing. Both hold the same text: either the key as 64 hex digits, or
`passphrase:` followed by a MAVProxy passphrase (the rest of the line, spaces kept). In a key file, blank
lines and lines starting with `#` are skipped and exactly one key line must remain. `write_key_file`
writes the 64 hex digits with mode 0600 and never overwrites.

A signed frame (incompat flag bit 0) ends in 13 bytes: link id (1), timestamp (6, little endian, in
10 microsecond units since 2015-01-01T00:00:00Z) and signature (6) = the first 6 bytes of
sha256(key + every byte of the frame before the signature). Verification follows the MAVLink C library
that ArduPilot runs: the signature is checked first; then the timestamp must be newer than the last one
accepted from the same stream (link id, system id, component id: replays are refused); a stream not
seen before is accepted only if its timestamp is at most one minute behind ours. Our timestamp is the
wall clock, never going backwards, and advances to any newer timestamp accepted (as MAVLink requires).
pymavlink's own parser records a stream's timestamp before it checks the signature, so one forged frame
with a far-future timestamp would lock the real sender out; this module does not use it for incoming
frames for that reason.

Differences from ArduPilot worth knowing: ArduPilot accepts unsigned frames on SERIAL0 (USB; in SITL
that is TCP 5760 + 10*instance) and always accepts RADIO_STATUS/RADIO unsigned; it refuses SETUP_SIGNING
while armed. `UNSIGNED_ACCEPTED_MSG_IDS` names the two messages; what a receiver does with an
unsigned frame is the caller's choice (the verdict says what the frame was).

Use (the whole API):

    key = resolve_key(args.signing_key)          # bytes or None
    link = SignedLink(key, link_id=1)
    out = link.sign(frame)                       # the frame signed (None: MAVLink 1 or unknown id)
    verdict = link.verify(frame)                 # Verdict.OK, UNSIGNED, BAD_SIGNATURE, REPLAY, ...
    link.counts                                  # {verdict name: frames}
"""

from __future__ import annotations

import enum
import hashlib
import os
import re
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as _mav

from lfscan_cli.errors import ConfigError

ENV_VAR = "LFSCAN_SIGNING_KEY"
"""Environment variable holding a key line (64 hex digits, or `passphrase:TEXT`)."""
KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01T00:00:00Z: the zero of MAVLink signing timestamps."""
TIMESTAMP_UNITS_PER_S = 100_000
"""Signing timestamps count 10 microsecond units."""
NEW_STREAM_MAX_AGE_S = 60.0
"""A stream seen for the first time may be at most this far behind our timestamp."""
SIGNATURE_BLOCK_BYTES = 13
UNSIGNED_ACCEPTED_MSG_IDS = frozenset({_mav.MAVLINK_MSG_ID_RADIO_STATUS, _mav.MAVLINK_MSG_ID_RADIO})
"""Messages ArduPilot takes unsigned on every link (radio modems cannot sign)."""

_MAGIC_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_HEADER_V2_BYTES = 10
_PASS_PREFIX = "passphrase:"
_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


class Verdict(enum.Enum):
    """What `SignedLink.verify` found in one frame."""

    OK = "ok"
    """Signed with our key, timestamp fresh."""
    UNSIGNED = "unsigned"
    """A MAVLink 2 frame without a signature."""
    MAVLINK1 = "mavlink1"
    """A MAVLink 1 frame (it cannot carry a signature)."""
    BAD_SIGNATURE = "bad_signature"
    """Signed, but not with our key (or altered on the way)."""
    REPLAY = "replay"
    """Correctly signed, but not newer than the last frame accepted from its stream."""
    STALE_STREAM = "stale_stream"
    """Correctly signed, first of its stream, but over a minute older than our timestamp."""
    MALFORMED = "malformed"
    """Too short, or its length does not match its header."""


# == keys ============================================================================================
def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's `signing setup PASSPHRASE` uses: sha256 of the passphrase's bytes."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str, source: str) -> bytes:
    """A key from one key line (64 hex digits, or `passphrase:TEXT`); `source` names it in errors."""
    line = text.strip("\r\n")
    if line.startswith(_PASS_PREFIX):
        passphrase = line[len(_PASS_PREFIX) :]
        if not passphrase:
            raise ConfigError(f"{source}: empty passphrase after 'passphrase:'")
        return key_from_passphrase(passphrase)
    line = line.strip()
    if _HEX_KEY.fullmatch(line):
        return bytes.fromhex(line)
    raise ConfigError(
        f"{source}: a signing key is 64 hex digits (32 bytes) or 'passphrase:' and a MAVProxy passphrase"
    )


def load_key_file(path: str | Path) -> bytes:
    """The key in a key file (see the module docstring for the format)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"signing key file {p}: {e.strerror or e}") from None
    if len(raw) > 4096:
        raise ConfigError(f"signing key file {p}: {len(raw)} bytes, a key file is one short line")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"signing key file {p}: not text (64 hex digits or 'passphrase:...')") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) != 1:
        raise ConfigError(f"signing key file {p}: {len(lines)} key lines, expected exactly one")
    return parse_key(lines[0], f"signing key file {p}")


def write_key_file(path: str | Path, key: bytes) -> Path:
    """Write `key` as 64 hex digits, readable by its owner only; an existing file is refused."""
    _check_key(key)
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(f"signing key file {p} exists: not overwritten") from None
    except OSError as e:
        raise ConfigError(f"signing key file {p}: {e.strerror or e}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    return p


def resolve_key(path: str | Path | None, environ: Mapping[str, str] | None = None) -> bytes | None:
    """The key to sign with: from `path` if given, else from LFSCAN_SIGNING_KEY, else None (no signing)."""
    if path is not None:
        return load_key_file(path)
    env = os.environ if environ is None else environ
    value = env.get(ENV_VAR)
    if value is None or value.strip() == "":
        return None
    return parse_key(value, f"environment variable {ENV_VAR}")


def _check_key(key: bytes) -> None:
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
        raise ConfigError(f"a signing key is {KEY_BYTES} bytes")


def signing_timestamp(unix_s: float) -> int:
    """A UNIX time as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


def is_disable_key(secret_key: bytes, initial_timestamp: int) -> bool:
    """SETUP_SIGNING with an all-zero key and zero timestamp switches signing off (MAVLink rule)."""
    return initial_timestamp == 0 and not any(secret_key)


# == frames ==========================================================================================
class SignedLink:
    """Signs outgoing and verifies incoming MAVLink 2 frames of one link with one key.

    Not thread-safe: use one instance per thread (or guard it), as each direction keeps state.
    `clock` returns UNIX seconds (tests pass a fake one).
    """

    def __init__(self, key: bytes, link_id: int = 0, clock: Callable[[], float] = time.time) -> None:
        _check_key(key)
        if not 0 <= int(link_id) <= 255:
            raise ConfigError(f"signing link id {link_id} outside 0..255")
        self.key = bytes(key)
        self.link_id = int(link_id)
        self._clock = clock
        self._timestamp = 0
        self._streams: dict[tuple[int, int, int], int] = {}
        self.counts: dict[str, int] = {v.value: 0 for v in Verdict}
        """Frames seen by `verify`, by verdict value."""

    def timestamp(self) -> int:
        """Our signing timestamp now: the wall clock, or newer if a peer's accepted frame was newer."""
        self._timestamp = max(self._timestamp, signing_timestamp(self._clock()))
        return self._timestamp

    def sign(self, frame: bytes) -> bytes | None:
        """`frame` (one whole MAVLink 2 frame, signed or not) signed with our key and a fresh timestamp.

        None for a MAVLink 1 frame or a message id this dialect does not know (its CRC cannot be redone).
        """
        if len(frame) < _HEADER_V2_BYTES + 2 or frame[0] != _MAGIC_V2:
            return None
        plen = frame[1]
        body_end = _HEADER_V2_BYTES + plen
        if len(frame) < body_end + 2:
            return None
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        msgtype = _mav.mavlink_map.get(msgid)
        if msgtype is None:
            return None
        buf = bytearray(frame[:body_end])
        buf[2] |= _IFLAG_SIGNED
        crc = _mav.x25crc(buf[1:])
        crc.accumulate(bytes([msgtype.crc_extra]))
        buf += struct.pack("<H", crc.crc)
        ts = self.timestamp()
        self._timestamp = ts + 1  # each frame a new timestamp
        buf += bytes([self.link_id]) + struct.pack("<Q", ts)[:6]
        buf += hashlib.sha256(self.key + bytes(buf)).digest()[:6]
        return bytes(buf)

    def verify(self, frame: bytes) -> Verdict:
        """Check one whole frame; counts it in `counts` under its verdict."""
        verdict = self._verify(frame)
        self.counts[verdict.value] += 1
        return verdict

    def _verify(self, frame: bytes) -> Verdict:
        if len(frame) < 8:
            return Verdict.MALFORMED
        if frame[0] != _MAGIC_V2:
            return Verdict.MAVLINK1
        plen = frame[1]
        signed = bool(frame[2] & _IFLAG_SIGNED)
        expect = _HEADER_V2_BYTES + plen + 2 + (SIGNATURE_BLOCK_BYTES if signed else 0)
        if len(frame) != expect:
            return Verdict.MALFORMED
        if not signed:
            return Verdict.UNSIGNED
        want = hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6]
        if want != bytes(frame[-6:]):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAY
        elif ts + int(NEW_STREAM_MAX_AGE_S * TIMESTAMP_UNITS_PER_S) < self.timestamp():
            return Verdict.STALE_STREAM
        self._streams[stream] = ts
        self._timestamp = max(self._timestamp, ts)
        return Verdict.OK


def frame_msgid(frame: bytes) -> int | None:
    """The message id of a whole MAVLink 1 or 2 frame, or None if too short to say."""
    if len(frame) >= 10 and frame[0] == _MAGIC_V2:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return None

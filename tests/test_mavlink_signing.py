"""MAVLink 2 signing on raw frames, checked against pymavlink both ways."""

from __future__ import annotations

import os
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli import mavlink_signing as ms
from lfscan_cli.errors import ConfigError

KEY = ms.key_from_passphrase("correct horse")


def _frame(sysid: int = 255, msg: str = "heartbeat") -> bytes:
    m = mav.MAVLink(None, sysid, 190)
    if msg == "heartbeat":
        return m.heartbeat_encode(6, 8, 0, 0, 0).pack(m)
    return m.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(m)


def test_key_from_passphrase_is_mavproxys() -> None:
    import hashlib

    assert ms.key_from_passphrase("abc") == hashlib.sha256(b"abc").digest()


def test_signed_frame_is_accepted_by_pymavlink() -> None:
    signed = ms.SignedLink(KEY, link_id=3).sign(_frame(msg="command"))
    assert signed is not None
    rx = mav.MAVLink(None, 1, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = ms.signing_timestamp(time.time())
    m = rx.parse_char(signed)
    assert m is not None and m.get_type() == "COMMAND_LONG" and m._signed and m._link_id == 3
    other = mav.MAVLink(None, 1, 1)
    other.signing.secret_key = ms.key_from_passphrase("wrong")
    with pytest.raises(mav.MAVError):
        other.parse_char(signed)


def test_verify_pymavlink_frames_and_refuse_replay_unsigned_and_forged() -> None:
    tx = mav.MAVLink(None, 1, 1)
    tx.signing.secret_key = KEY
    tx.signing.sign_outgoing = True
    tx.signing.link_id = 0
    tx.signing.timestamp = ms.signing_timestamp(time.time())
    f1 = tx.heartbeat_encode(2, 3, 0, 0, 0).pack(tx)
    f2 = tx.heartbeat_encode(2, 3, 0, 0, 0).pack(tx)
    rx = ms.SignedLink(KEY)
    assert rx.verify(f1) is ms.Verdict.OK
    assert rx.verify(f1) is ms.Verdict.REPLAY
    assert rx.verify(f2) is ms.Verdict.OK
    assert rx.verify(_frame()) is ms.Verdict.UNSIGNED
    forged = bytearray(f2)
    forged[12] ^= 1  # one payload bit
    assert rx.verify(bytes(forged)) is ms.Verdict.BAD_SIGNATURE
    assert ms.SignedLink(ms.key_from_passphrase("x")).verify(f2) is ms.Verdict.BAD_SIGNATURE
    assert rx.counts["ok"] == 2 and rx.counts["replay"] == 1 and rx.counts["bad_signature"] == 1


def test_a_forged_future_timestamp_does_not_lock_out_the_sender() -> None:
    good = ms.SignedLink(KEY, link_id=5)
    f = good.sign(_frame())
    assert f is not None
    forged = bytearray(f)
    forged[-12:-6] = (2**47).to_bytes(6, "little")  # far future, signature now wrong
    rx = ms.SignedLink(KEY)
    assert rx.verify(bytes(forged)) is ms.Verdict.BAD_SIGNATURE
    assert rx.verify(f) is ms.Verdict.OK


def test_stale_new_stream_and_timestamps_only_increase() -> None:
    now = [time.time()]
    old = ms.SignedLink(KEY, clock=lambda: now[0] - 120.0).sign(_frame())
    rx = ms.SignedLink(KEY, clock=lambda: now[0])
    assert rx.verify(old) is ms.Verdict.STALE_STREAM
    tx = ms.SignedLink(KEY, clock=lambda: now[0])
    a, b = tx.sign(_frame()), tx.sign(_frame())
    assert int.from_bytes(b[-12:-6], "little") > int.from_bytes(a[-12:-6], "little")
    assert ms.SignedLink(KEY).sign(b"\xfe\x09" + bytes(15)) is None  # MAVLink 1 cannot be signed


def test_key_files_and_environment(tmp_path) -> None:
    p = ms.write_key_file(tmp_path / "k", KEY)
    assert os.stat(p).st_mode & 0o777 == 0o600
    assert ms.load_key_file(p) == KEY
    with pytest.raises(ConfigError, match="exists"):
        ms.write_key_file(p, KEY)
    (tmp_path / "pass").write_text("# MAVProxy passphrase\npassphrase:correct horse\n")
    assert ms.load_key_file(tmp_path / "pass") == KEY
    (tmp_path / "bad").write_text("0123\n")
    with pytest.raises(ConfigError, match="64 hex digits"):
        ms.load_key_file(tmp_path / "bad")
    with pytest.raises(ConfigError, match="No such file"):
        ms.load_key_file(tmp_path / "missing")
    assert ms.resolve_key(None, {}) is None
    assert ms.resolve_key(None, {ms.ENV_VAR: KEY.hex()}) == KEY
    assert ms.resolve_key(p, {ms.ENV_VAR: "passphrase:other"}) == KEY

"""The one events.jsonl writer and reader: whole lines, a torn last line flagged, damage refused."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.errors import LogError, LogFormatError
from lfscan_cli.logs.events import EventLog, read_events


def _write(path: Path, n: int = 3) -> None:
    with EventLog(path) as ev:
        for i in range(n):
            ev.log("follower_target", t_unix_s=100.0 + i, sysid=2, north_m=np.float64(i), bad=float("nan"))


def test_roundtrip_makes_values_json_safe(tmp_path: Path) -> None:
    p = tmp_path / "events.jsonl"
    _write(p)
    e = read_events(p)
    assert [x["t_unix_s"] for x in e] == [100.0, 101.0, 102.0]
    assert e[1]["north_m"] == 1.0 and e[0]["bad"] is None and not e.torn_last_line and e.warnings == []


def test_torn_last_line_is_skipped_and_flagged(tmp_path: Path) -> None:
    p = tmp_path / "events.jsonl"
    _write(p)
    with open(p, "ab") as f:
        f.write(b'{"t_unix_s": 103.0, "kind": "follo')
    e = read_events(p)
    assert len(e) == 3 and e.torn_last_line
    assert len(e.warnings) == 1 and "torn last line" in e.warnings[0]


def test_a_torn_multibyte_character_is_a_torn_line(tmp_path: Path) -> None:
    p = tmp_path / "events.jsonl"
    _write(p, 1)
    with open(p, "ab") as f:
        f.write('{"t_unix_s": 1.0, "kind": "note", "text": "\u00e9'.encode()[:-1])
    e = read_events(p)
    assert len(e) == 1 and e.torn_last_line


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (b"{not json", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"kind": "x"}', "t_unix_s"),
        (b'{"t_unix_s": NaN, "kind": "x"}', "NaN"),
        (b'{"t_unix_s": 1, "kind": 3}', "kind"),
        (b'{"t_unix_s": true, "kind": "x"}', "t_unix_s"),
        (b"\xff\xfe", "UTF-8"),
        (b"[" * 100_000, "nested"),
    ],
)
def test_damage_before_the_last_line_names_the_line(tmp_path: Path, bad: bytes, why: str) -> None:
    p = tmp_path / "events.jsonl"
    good = json.dumps({"t_unix_s": 1.0, "kind": "x"}).encode()
    p.write_bytes(good + b"\n" + bad + b"\n" + good + b"\n")
    with pytest.raises(LogFormatError, match=f":2: .*{why}"):
        read_events(p)


def test_a_damaged_last_line_with_its_newline_is_damage_not_a_tear(tmp_path: Path) -> None:
    # The writer writes a line and its newline in one write: a whole bad line was not torn.
    p = tmp_path / "events.jsonl"
    p.write_bytes(b'{"t_unix_s": 1, "kind": "x"}\n{broken}\n')
    with pytest.raises(LogFormatError, match=":2:"):
        read_events(p)


def test_missing_file_and_folder_are_log_errors(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such event log"):
        read_events(tmp_path / "nope.jsonl")
    with pytest.raises(LogError, match="folder"):
        read_events(tmp_path)


def test_concurrent_writers_leave_whole_lines(tmp_path: Path) -> None:
    p = tmp_path / "events.jsonl"
    ev = EventLog(p)
    seen: list[str] = []
    ev.add_listener(lambda e: seen.append(e["kind"]))
    ev.add_listener(lambda e: 1 / 0)  # a broken display hook does not break logging

    def worker(k: int) -> None:
        for i in range(200):
            ev.log(f"w{k}", payload="x" * (i % 50))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ev.close()
    ev.log("after_close")  # ignored, not an error
    e = read_events(p)
    assert len(e) == 800 and len(seen) == 801 and not e.torn_last_line
    assert sorted({x["kind"] for x in e}) == ["w0", "w1", "w2", "w3"]

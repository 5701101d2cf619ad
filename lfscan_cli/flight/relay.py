"""A recording MAVLink relay between MAVSDK and one vehicle.

MAVSDK 4 hands out parsed messages, not the raw frames, so the tlog is written here: each vehicle's
link is `MAVSDK (udpin on a loopback port) <-> Relay <-> vehicle (udpin / udpout / tcpout / tcpin)`.
The relay passes whole MAVLink frames in both directions and records each, stamped with the UNIX
time it passed through, into the shared tlog. It is also the link's guard: from the vehicle side only
frames with a right CRC pass (and, once the link knows its vehicle's system id, only that system's;
with a signing key only validly signed ones); a udpin link answers only the address those frames come
from; everything refused is counted (`RelayStats`). With a signing key it signs what MAVSDK sends
(MAVSDK itself carries no signing). No message is decoded beyond the frame header and CRC, so it
works the same for the embedded simulator, ArduPilot SITL and real vehicles behind a UDP or TCP
telemetry bridge.
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

from lfscan_cli.errors import LinkError

_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD


def frame_length(buf: bytes | bytearray | memoryview, i: int) -> int | None:
    """Length in bytes of the MAVLink frame starting at `buf[i]` (a magic byte), or None if not whole yet."""
    if i + 3 > len(buf):
        return None
    magic = buf[i]
    plen = buf[i + 1]
    if magic == _MAGIC_V1:
        return 6 + plen + 2
    # MAVLink 2: 10-byte header, payload, CRC, and a 13-byte signature when incompat flag bit 0 is set.
    return 10 + plen + 2 + (13 if buf[i + 2] & 0x01 else 0)


class FrameSplitter:
    """Cuts a byte stream into MAVLink frames; bytes between frames (garbage) are dropped."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.dropped_bytes = 0
        """Bytes thrown away so far (between frames, or a stream that never made one)."""

    def feed(self, data: bytes) -> list[bytes]:
        """Frames completed by `data` (raw bytes, header to CRC/signature included)."""
        self._buf += data
        out: list[bytes] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != _MAGIC_V1 and b != _MAGIC_V2:
                i += 1
                self.dropped_bytes += 1
                continue
            ln = frame_length(buf, i)
            if ln is None or i + ln > n:
                break
            out.append(bytes(buf[i : i + ln]))
            i += ln
        del buf[:i]
        # A stream that never produces a frame must not grow without bound.
        if len(buf) > 65536:
            self.dropped_bytes += len(buf) - 300
            del buf[:-300]
        return out


def split_datagram(data: bytes) -> list[bytes]:
    """Frames of one UDP datagram (a datagram never carries part of a frame)."""
    return FrameSplitter().feed(data)


def split_datagram_counted(data: bytes) -> tuple[list[bytes], int]:
    """(frames of one UDP datagram, bytes of it that belong to no whole frame)."""
    sp = FrameSplitter()
    frames = sp.feed(data)
    return frames, sp.dropped_bytes + len(sp._buf)


@dataclass(frozen=True)
class Endpoint:
    """A parsed vehicle URL: transport kind ('udpin', 'udpout', 'tcpout', 'tcpin'), host and port."""

    kind: str
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"{self.kind}://{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """Parse a MAVSDK-style connection URL; serial links and bad URLs are a LinkError.

    `udp://` and `tcp://` keep MAVSDK's legacy meanings (listen for UDP, connect for TCP).
    """
    u = urlparse(url)
    scheme = (u.scheme or "").lower()
    kinds = {
        "udpin": "udpin",
        "udp": "udpin",
        "udpout": "udpout",
        "tcpout": "tcpout",
        "tcp": "tcpout",
        "tcpin": "tcpin",
    }
    if scheme in ("serial", "serial_flowcontrol"):
        raise LinkError(
            f"{url}: serial links cannot be recorded by the relay; bridge the radio to UDP "
            "(e.g. mavproxy --out udpin:0.0.0.0:14550) and connect to that"
        )
    if scheme not in kinds:
        raise LinkError(
            f"{url}: unsupported connection URL (use udpin://, udpout://, tcpout:// or tcpin://HOST:PORT)"
        )
    try:
        port = u.port
    except ValueError:
        port = None
    if port is None:
        raise LinkError(f"{url}: connection URL needs a port, e.g. udpin://0.0.0.0:14540")
    host = u.hostname or ("0.0.0.0" if kinds[scheme] in ("udpin", "tcpin") else "127.0.0.1")
    return Endpoint(kinds[scheme], host, int(port))


def check_urls(leader_url: str, follower_url: str) -> None:
    """LinkError when either URL is bad or both name the same link (one socket cannot serve two vehicles)."""
    a, b = parse_url(leader_url), parse_url(follower_url)
    if a.kind != b.kind or a.port != b.port:
        return
    listening = a.kind in ("udpin", "tcpin")
    if listening or _same_host(a.host, b.host):
        raise LinkError(
            f"leader and follower use the same link ({a.url} and {b.url}): give each vehicle its own port"
        )


def parse_gcs_out(spec: str) -> tuple[str, int]:
    """(host, port) of a ground-station output `udp:HOST:PORT` (MAVProxy's --out spelling; also
    udp://HOST:PORT or udpout://HOST:PORT). LinkError for anything else."""
    text = spec.strip()
    for prefix in ("udpout://", "udp://", "udpout:", "udp:"):
        if text.lower().startswith(prefix):
            text = text[len(prefix) :]
            break
    else:
        raise LinkError(f"--gcs-out {spec}: give udp:HOST:PORT (e.g. udp:127.0.0.1:14550 for QGroundControl)")
    host, sep, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not host or not 1 <= p <= 65535:
        raise LinkError(f"--gcs-out {spec}: give udp:HOST:PORT (e.g. udp:127.0.0.1:14550 for QGroundControl)")
    try:
        return socket.gethostbyname(host), p
    except OSError:
        raise LinkError(f"--gcs-out {spec}: unknown host {host}") from None


def _same_host(x: str, y: str) -> bool:
    local = {"localhost", "127.0.0.1", "::1", "0.0.0.0"}
    return x == y or (x in local and y in local)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on `host` that was free a moment ago (for MAVSDK's side of a relay)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        return int(s.getsockname()[1])
    finally:
        s.close()


class RelayStats:
    """What one relay passed and what it refused (counts since start)."""

    FIELDS = (
        "frames_from_vehicle",
        "frames_to_vehicle",
        "junk_datagrams",
        "junk_bytes",
        "bad_crc_frames",
        "unverifiable_frames",
        "foreign_frames",
        "unsigned_frames",
        "bad_signature_frames",
        "unsigned_outgoing_dropped",
    )

    def __init__(self) -> None:
        for f in self.FIELDS:
            setattr(self, f, 0)
        self.other_autopilots: set[int] = set()
        """System ids of other autopilots heard (and ignored) after the link was pinned."""
        self.peer: str | None = None
        """The address commands go to (udpin: the one that last sent a valid frame of the vehicle)."""

    @property
    def refused(self) -> int:
        """Everything received from the vehicle side that was not passed on."""
        return (
            self.junk_datagrams
            + self.bad_crc_frames
            + self.unverifiable_frames
            + self.foreign_frames
            + self.unsigned_frames
            + self.bad_signature_frames
        )

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {f: int(getattr(self, f)) for f in self.FIELDS}
        d["refused"] = self.refused
        d["other_autopilots"] = sorted(self.other_autopilots)
        d["peer"] = self.peer
        return d


MAVSDK_DATAGRAM_BYTES = 1024
"""Largest UDP datagram the relay hands MAVSDK (frames are never split across two)."""


def _datagrams(frames: list[bytes]) -> list[bytes]:
    """Whole frames packed into datagrams of at most MAVSDK_DATAGRAM_BYTES (a longer frame alone)."""
    out: list[bytes] = []
    cur = bytearray()
    for fr in frames:
        if cur and len(cur) + len(fr) > MAVSDK_DATAGRAM_BYTES:
            out.append(bytes(cur))
            cur = bytearray()
        cur += fr
    if cur:
        out.append(bytes(cur))
    return out


def frame_check(frame: bytes) -> str | None:
    """None for a whole MAVLink frame whose CRC is right; else why not ('bad_crc' or 'unverifiable':
    a message id the dialect does not know, so its CRC cannot be checked)."""
    if len(frame) < 8:
        return "bad_crc"
    if frame[0] == _MAGIC_V2:
        if len(frame) < 12:
            return "bad_crc"
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        end = 10 + frame[1]
    elif frame[0] == _MAGIC_V1:
        msgid = frame[5]
        end = 6 + frame[1]
    else:
        return "bad_crc"
    msgtype = _dialect().mavlink_map.get(msgid)
    if msgtype is None:
        return "unverifiable"
    if len(frame) < end + 2:
        return "bad_crc"
    crc = _dialect().x25crc(frame[1:end])
    crc.accumulate(bytes([msgtype.crc_extra]))
    return None if crc.crc == (frame[end] | (frame[end + 1] << 8)) else "bad_crc"


def frame_sysid(frame: bytes) -> int:
    return frame[5] if frame[0] == _MAGIC_V2 else frame[3]


def is_autopilot_heartbeat(frame: bytes) -> bool:
    """HEARTBEAT (id 0) from component 1 (the autopilot)."""
    if frame[0] == _MAGIC_V2:
        return len(frame) >= 10 and frame[7] == 0 and frame[8] == 0 and frame[9] == 0 and frame[6] == 1
    return len(frame) >= 6 and frame[5] == 0 and frame[4] == 1


_DIALECT: Any = None


def _dialect() -> Any:
    global _DIALECT
    if _DIALECT is None:
        from pymavlink.dialects.v20 import ardupilotmega

        _DIALECT = ardupilotmega
    return _DIALECT


class Relay:
    """Forward and record MAVLink between MAVSDK (loopback UDP) and one vehicle endpoint.

    Only whole MAVLink frames with a right CRC pass from the vehicle side; once `pin(sysid)` is
    called (or `sysid` given), only that system's frames pass and, on a udpin link, commands go only
    to the address that last sent one of them (a stranger's datagrams, valid or not, never redirect
    them). With a signing key, outgoing frames are signed and incoming ones must carry a valid
    signature (RADIO_STATUS excepted, as ArduPilot does). Everything refused is counted in `stats`.
    With `gcs_out` (a UDP socket and address), every frame passed from the vehicle is also sent
    there, read-only: nothing that arrives on that socket is read or forwarded.

    Call `start(timeout_s)`; give MAVSDK `mavsdk_url`. `stop()` joins the thread and closes the sockets.
    """

    def __init__(
        self,
        vehicle_url: str,
        tlog: Any,
        *,
        name: str = "vehicle",
        on_vehicle_frame: Callable[[bytes, float], None] | None = None,
        sysid: int | None = None,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        gcs_out: tuple[socket.socket, tuple[str, int]] | None = None,
    ) -> None:
        self.endpoint = parse_url(vehicle_url)
        self.name = name
        self._tlog = tlog
        self._on_vehicle_frame = on_vehicle_frame
        # MAVSDK's port comes from the kernel's ephemeral range; a vehicle port not yet bound (this
        # relay binds it in start()) can be handed out again, and then MAVSDK's bind fails.
        self._mavsdk_port = free_udp_port()
        while self._mavsdk_port == self.endpoint.port:
            self._mavsdk_port = free_udp_port()
        self.mavsdk_url = f"udpin://127.0.0.1:{self._mavsdk_port}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._veh: socket.socket | None = None
        self._listen: socket.socket | None = None
        self._veh_addr: tuple[str, int] | None = None
        self._gcs: socket.socket | None = None
        self._tcp_split = FrameSplitter()
        self.sysid: int | None = None if sysid is None else int(sysid)
        self.stats = RelayStats()
        self._sign_out = None
        self._verify_in = None
        if signing_key is not None:
            from lfscan_cli.mavlink_signing import SignedLink

            self._sign_out = SignedLink(signing_key, link_id=signing_link_id)
            self._verify_in = SignedLink(signing_key, link_id=signing_link_id)
        self._gcs_out = gcs_out
        self.last_vehicle_rx_unix_s = 0.0
        self.error: str | None = None

    @property
    def frames_from_vehicle(self) -> int:
        return self.stats.frames_from_vehicle

    @property
    def frames_to_vehicle(self) -> int:
        return self.stats.frames_to_vehicle

    @property
    def signing(self) -> bool:
        return self._sign_out is not None

    def pin(self, sysid: int) -> None:
        """From now on only system `sysid`'s frames pass, and only its address gets commands."""
        self.sysid = int(sysid)

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self, connect_timeout_s: float = 10.0) -> None:
        """Open both sides (for tcpout: connect, retrying until `connect_timeout_s`)."""
        ep = self.endpoint
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", 0))
        gcs.setblocking(False)
        self._gcs = gcs
        try:
            if ep.kind == "udpin":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                # No SO_REUSEADDR: two listeners on one UDP port would each get part of the traffic.
                s.bind((ep.host, ep.port))
                s.setblocking(False)
                self._veh = s
            elif ep.kind == "udpout":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("0.0.0.0", 0))
                s.setblocking(False)
                self._veh = s
                self._veh_addr = (socket.gethostbyname(ep.host), ep.port)
            elif ep.kind == "tcpout":
                self._veh = self._tcp_connect(connect_timeout_s)
            elif ep.kind == "tcpin":
                ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                ls.bind((ep.host, ep.port))
                ls.listen(1)
                ls.setblocking(False)
                self._listen = ls
        except OSError as e:
            self._close_all()
            raise LinkError(f"{self.name}: cannot open {ep.url}: {e.strerror or e}") from None
        self._thread = threading.Thread(target=self._run, name=f"relay-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_all()

    def _close_all(self) -> None:
        for s in (self._veh, self._listen, self._gcs):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass

    def _tcp_connect(self, timeout_s: float) -> socket.socket:
        ep = self.endpoint
        deadline = time.monotonic() + timeout_s
        last: OSError | None = None
        while True:
            try:
                s = socket.create_connection((ep.host, ep.port), timeout=max(0.2, min(2.0, timeout_s)))
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.setblocking(False)
                return s
            except OSError as e:
                last = e
            if time.monotonic() >= deadline or self._stop.is_set():
                raise LinkError(
                    f"{self.name}: cannot connect to {ep.url} within {timeout_s:g} s: "
                    f"{getattr(last, 'strerror', None) or last}"
                )
            # Waiting on the stop event instead of sleeping lets stop() cut a retry short.
            self._stop.wait(0.2)

    # --- forwarding ---------------------------------------------------------------------------

    def _accept(self, frame: bytes) -> bool:
        """Whether a frame from the vehicle side passes (CRC, signature, system id); counts refusals."""
        why = frame_check(frame)
        st = self.stats
        if why == "bad_crc":
            st.bad_crc_frames += 1
            return False
        if why == "unverifiable":
            st.unverifiable_frames += 1
            return False
        if self._verify_in is not None:
            from lfscan_cli.mavlink_signing import UNSIGNED_ACCEPTED_MSG_IDS, Verdict, frame_msgid

            verdict = self._verify_in.verify(frame)
            if verdict is not Verdict.OK:
                if verdict is Verdict.UNSIGNED and frame_msgid(frame) in UNSIGNED_ACCEPTED_MSG_IDS:
                    pass
                elif verdict in (Verdict.UNSIGNED, Verdict.MAVLINK1):
                    st.unsigned_frames += 1
                    return False
                else:
                    st.bad_signature_frames += 1
                    return False
        if self.sysid is not None and frame_sysid(frame) != self.sysid:
            st.foreign_frames += 1
            if is_autopilot_heartbeat(frame):
                st.other_autopilots.add(frame_sysid(frame))
            return False
        return True

    def _from_vehicle(
        self, data: bytes, t: float, addr: tuple[str, int] | None, split: FrameSplitter | None
    ) -> list[bytes]:
        """The accepted frames of `data` (recorded, announced, copied to the ground station)."""
        if split is not None:
            before = split.dropped_bytes
            frames = split.feed(data)
            self.stats.junk_bytes += split.dropped_bytes - before
        else:
            frames, dropped = split_datagram_counted(data)
            self.stats.junk_bytes += dropped
        good = [fr for fr in frames if self._accept(fr)]
        if not good:
            if split is None:
                self.stats.junk_datagrams += 1
            return []
        if (
            addr is not None
            and self.endpoint.kind == "udpin"
            and (self.sysid is not None or any(is_autopilot_heartbeat(fr) for fr in good))
        ):
            # Commands go back to where the vehicle's valid frames come from, never to a stranger's.
            self._veh_addr = addr
            self.stats.peer = f"{addr[0]}:{addr[1]}"
        for fr in good:
            self._tlog.write(fr, t)
            if self._on_vehicle_frame is not None:
                self._on_vehicle_frame(fr, t)
            if self._gcs_out is not None:
                try:
                    self._gcs_out[0].sendto(fr, self._gcs_out[1])
                except OSError:
                    pass  # a ground station that is not there must not disturb the flight
        self.stats.frames_from_vehicle += len(good)
        self.last_vehicle_rx_unix_s = t
        return good

    def _to_vehicle(self, data: bytes, t: float) -> bytes:
        """MAVSDK's frames as they go out (signed with a key), recorded."""
        frames = split_datagram(data)
        if self._sign_out is not None:
            signed = []
            for fr in frames:
                s = self._sign_out.sign(fr)
                if s is None:
                    self.stats.unsigned_outgoing_dropped += 1
                    continue
                signed.append(s)
            frames = signed
        for fr in frames:
            self._tlog.write(fr, t)
        self.stats.frames_to_vehicle += len(frames)
        return b"".join(frames)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        assert self._gcs is not None
        sel.register(self._gcs, selectors.EVENT_READ, "gcs")
        if self._veh is not None:
            sel.register(self._veh, selectors.EVENT_READ, "veh")
        if self._listen is not None:
            sel.register(self._listen, selectors.EVENT_READ, "listen")
        mavsdk_addr = ("127.0.0.1", self._mavsdk_port)
        tcp = self.endpoint.kind in ("tcpout", "tcpin")
        try:
            while not self._stop.is_set():
                if tcp and self._veh is None and self.endpoint.kind == "tcpout":
                    try:
                        self._veh = self._tcp_connect(1.0)
                        self._tcp_split = FrameSplitter()
                        sel.register(self._veh, selectors.EVENT_READ, "veh")
                    except LinkError:
                        continue
                for key, _ in sel.select(timeout=0.2):
                    tag = key.data
                    if tag == "listen":
                        assert self._listen is not None
                        try:
                            conn, _addr = self._listen.accept()
                        except OSError:
                            continue
                        conn.setblocking(False)
                        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        if self._veh is not None:
                            sel.unregister(self._veh)
                            self._veh.close()
                        self._veh = conn
                        self._tcp_split = FrameSplitter()
                        sel.register(conn, selectors.EVENT_READ, "veh")
                    elif tag == "veh":
                        sock = key.fileobj
                        # A flood must not starve the other direction: a bounded batch per wake-up.
                        for _ in range(1 if tcp else 64):
                            try:
                                if tcp:
                                    data = sock.recv(65536)  # type: ignore[union-attr]
                                    if not data:
                                        raise ConnectionResetError("closed by peer")
                                    addr = None
                                else:
                                    data, addr = sock.recvfrom(65536)  # type: ignore[union-attr]
                            except (BlockingIOError, InterruptedError):
                                break
                            except OSError as e:
                                if tcp:
                                    self.error = f"{self.endpoint.url}: {e}"
                                    sel.unregister(sock)
                                    sock.close()  # type: ignore[union-attr]
                                    self._veh = None
                                break
                            out = self._from_vehicle(
                                data, time.time(), addr, self._tcp_split if tcp else None
                            )
                            # To MAVSDK in datagrams of at most MAVSDK_DATAGRAM_BYTES: a TCP read can
                            # hold a whole parameter list, far more than MAVSDK reads in one datagram.
                            for chunk in _datagrams(out):
                                try:
                                    self._gcs.sendto(chunk, mavsdk_addr)
                                except OSError:
                                    pass  # MAVSDK not listening yet: it will get the next one
                    elif tag == "gcs":
                        try:
                            data, _ = self._gcs.recvfrom(65536)
                        except (BlockingIOError, InterruptedError, OSError):
                            continue
                        # Only what really goes out is recorded (a udpin link has no peer until it hears one).
                        if self._veh is None or (not tcp and self._veh_addr is None):
                            continue
                        out = self._to_vehicle(data, time.time())
                        if not out:
                            continue
                        try:
                            if tcp:
                                self._veh.sendall(out)
                            elif self._veh_addr is not None:
                                self._veh.sendto(out, self._veh_addr)
                        except (BlockingIOError, InterruptedError):
                            pass
                        except OSError as e:
                            self.error = f"{self.endpoint.url}: {e}"
        finally:
            sel.close()

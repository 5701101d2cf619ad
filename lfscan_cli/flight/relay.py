"""A recording MAVLink relay between MAVSDK and one vehicle.

MAVSDK 4 hands out parsed messages, not the raw frames, so the tlog is written here: each vehicle's
link is `MAVSDK (udpin on a loopback port) <-> Relay <-> vehicle (udpin / udpout / tcpout / tcpin)`.
The relay forwards bytes unchanged in both directions and records every whole MAVLink frame it sees,
stamped with the UNIX time it passed through, into the shared tlog. It is transport only (no message
is decoded beyond the frame header), so it works the same for the embedded simulator, ArduPilot SITL
and real vehicles behind a UDP or TCP telemetry bridge.
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlparse

from lfscan_cli.errors import LinkError
from lfscan_cli.flight.runlog import TlogWriter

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
                continue
            ln = frame_length(buf, i)
            if ln is None or i + ln > n:
                break
            out.append(bytes(buf[i : i + ln]))
            i += ln
        del buf[:i]
        # A stream that never produces a frame must not grow without bound.
        if len(buf) > 65536:
            del buf[:-300]
        return out


def split_datagram(data: bytes) -> list[bytes]:
    """Frames of one UDP datagram (a datagram never carries part of a frame)."""
    return FrameSplitter().feed(data)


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


class Relay:
    """Forward and record MAVLink between MAVSDK (loopback UDP) and one vehicle endpoint.

    Call `start(timeout_s)`; give MAVSDK `mavsdk_url`. `stop()` joins the thread and closes the sockets.
    """

    def __init__(
        self,
        vehicle_url: str,
        tlog: TlogWriter,
        *,
        name: str = "vehicle",
        on_vehicle_frame: Callable[[bytes, float], None] | None = None,
    ) -> None:
        self.endpoint = parse_url(vehicle_url)
        self.name = name
        self._tlog = tlog
        self._on_vehicle_frame = on_vehicle_frame
        self._mavsdk_port = free_udp_port()
        self.mavsdk_url = f"udpin://127.0.0.1:{self._mavsdk_port}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._veh: socket.socket | None = None
        self._listen: socket.socket | None = None
        self._veh_addr: tuple[str, int] | None = None
        self._gcs: socket.socket | None = None
        self._tcp_split = FrameSplitter()
        self.frames_from_vehicle = 0
        self.frames_to_vehicle = 0
        self.last_vehicle_rx_unix_s = 0.0
        self.error: str | None = None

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

    def _record(self, data: bytes, t: float, from_vehicle: bool, split: FrameSplitter | None) -> None:
        frames = split.feed(data) if split is not None else split_datagram(data)
        for fr in frames:
            self._tlog.write(fr, t)
            if from_vehicle and self._on_vehicle_frame is not None:
                self._on_vehicle_frame(fr, t)
        if from_vehicle:
            self.frames_from_vehicle += len(frames)
            if frames:
                self.last_vehicle_rx_unix_s = t
        else:
            self.frames_to_vehicle += len(frames)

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
                        try:
                            if tcp:
                                data = sock.recv(65536)  # type: ignore[union-attr]
                                if not data:
                                    raise ConnectionResetError("closed by peer")
                                addr = None
                            else:
                                data, addr = sock.recvfrom(65536)  # type: ignore[union-attr]
                        except (BlockingIOError, InterruptedError):
                            continue
                        except OSError as e:
                            if tcp:
                                self.error = f"{self.endpoint.url}: {e}"
                                sel.unregister(sock)
                                sock.close()  # type: ignore[union-attr]
                                self._veh = None
                            continue
                        t = time.time()
                        if addr is not None and self.endpoint.kind == "udpin":
                            self._veh_addr = addr
                        self._record(data, t, True, self._tcp_split if tcp else None)
                        try:
                            self._gcs.sendto(data, mavsdk_addr)
                        except OSError:
                            pass  # MAVSDK not listening yet: it will get the next one
                    elif tag == "gcs":
                        try:
                            data, _ = self._gcs.recvfrom(65536)
                        except (BlockingIOError, InterruptedError, OSError):
                            continue
                        t = time.time()
                        # Only what really goes out is recorded (a udpin link has no peer until it hears one).
                        if self._veh is None or (not tcp and self._veh_addr is None):
                            continue
                        self._record(data, t, False, None)
                        try:
                            if tcp:
                                self._veh.sendall(data)
                            elif self._veh_addr is not None:
                                self._veh.sendto(data, self._veh_addr)
                        except (BlockingIOError, InterruptedError):
                            pass
                        except OSError as e:
                            self.error = f"{self.endpoint.url}: {e}"
        finally:
            sel.close()

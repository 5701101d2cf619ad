"""The MAVLink transport of one simulated vehicle (UDP like ArduPilot's udpclient, or a TCP server),
with the link faults applied per packet: loss, extra latency, jitter and outages.
"""

from __future__ import annotations

import errno
import heapq
import random
import socket
from dataclasses import dataclass

from lfscan_cli.errors import SimError
from lfscan_cli.sim.config import FaultConfig

_MAX_PENDING_BYTES = 256 * 1024


@dataclass
class LinkStats:
    """Packet counters of one link (MAVLink packets, both directions)."""

    sent: int = 0
    """Packets put on the wire to the client(s)."""
    dropped_out: int = 0
    """Outgoing packets dropped by loss or outage."""
    received: int = 0
    """Incoming packets passed on to the vehicle."""
    dropped_in: int = 0
    """Incoming packets dropped by loss or outage."""
    rejected_unsigned: int = 0
    """With signing on: incoming packets without a signature, ignored."""
    rejected_signature: int = 0
    """With signing on: incoming packets with a wrong signature or a replayed or stale timestamp, ignored."""


class LinkFaults:
    """Decides per packet whether it is dropped and how long it is held back."""

    def __init__(self, fault: FaultConfig, t0_mono: float, seed: int):
        self.fault = fault
        self.rng = random.Random(seed)
        self.outages: list[tuple[float, float]] = []
        if fault.outage_start_s is not None and fault.outage_duration_s > 0:
            start = t0_mono + fault.outage_start_s
            self.outages.append((start, start + fault.outage_duration_s))

    def in_outage(self, now: float) -> bool:
        """True while a link outage is under way."""
        return any(a <= now < b for a, b in self.outages)

    def start_outage(self, now: float, duration_s: float) -> None:
        """Cut the link from now for duration_s seconds."""
        self.outages = [(a, b) for a, b in self.outages if b > now]
        self.outages.append((now, now + duration_s))

    def verdict(self, now: float) -> float | None:
        """None to drop the packet, else the delay in seconds to hold it back."""
        if self.outages and self.in_outage(now):
            return None
        f = self.fault
        if f.packet_loss_pct > 0 and self.rng.random() * 100.0 < f.packet_loss_pct:
            return None
        delay = f.extra_latency_s
        if f.jitter_s > 0:
            delay += self.rng.random() * f.jitter_s
        return delay


class Link:
    """One vehicle's sockets. `send` queues outgoing packets, `poll_*` handle readiness and timers."""

    def __init__(self, sysid: int, transport: str, host: str, port: int, faults: LinkFaults):
        self.sysid = sysid
        self.transport = transport
        self.host = host
        self.port = port
        self.faults = faults
        self.stats = LinkStats()
        self._out_q: list[tuple[float, int, bytes]] = []
        self._in_q: list[tuple[float, int, object]] = []
        self._seq = 0
        self.udp: socket.socket | None = None
        self.server: socket.socket | None = None
        self.clients: list[socket.socket] = []
        self._pending: dict[socket.socket, bytearray] = {}
        self.udp_dest = (host, port)
        self.udp_peer: tuple[str, int] | None = None
        self.new_peer = False
        """Set when a new client appears (the vehicle greets it with a heartbeat at once)."""

    # -- set-up ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Bind the sockets; a port in use is a SimError."""
        try:
            if self.transport == "udp":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                loopback = self.host.startswith("127.") or self.host == "localhost"
                s.bind(("127.0.0.1" if loopback else "0.0.0.0", 0))
                # Room for bursts (a parameter upload, a GCS replaying) while the thread is busy.
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                s.setblocking(False)
                self.udp = s
            else:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind((self.host, self.port))
                except OSError as e:
                    s.close()
                    if e.errno == errno.EADDRINUSE:
                        raise SimError(
                            f"TCP port {self.port} (vehicle {self.sysid}) is already in use; "
                            "stop the other simulator or choose --port-base"
                        ) from None
                    raise SimError(f"cannot bind TCP {self.host}:{self.port}: {e.strerror}") from None
                s.listen(4)
                s.setblocking(False)
                self.server = s
        except SimError:
            raise
        except OSError as e:
            raise SimError(f"cannot open the link of vehicle {self.sysid}: {e.strerror or e}") from None

    def url(self) -> str:
        """The MAVSDK connection URL a client uses for this vehicle."""
        if self.transport == "udp":
            return f"udpin://0.0.0.0:{self.port}"
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"tcpout://{host}:{self.port}"

    def sockets(self) -> list[socket.socket]:
        """Sockets to watch for reading."""
        out: list[socket.socket] = []
        if self.udp is not None:
            out.append(self.udp)
        if self.server is not None:
            out.append(self.server)
        out.extend(self.clients)
        return out

    def close(self) -> None:
        """Close every socket (idempotent)."""
        for s in [self.udp, self.server, *self.clients]:
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.udp = self.server = None
        self.clients = []
        self._pending.clear()

    # -- receiving --------------------------------------------------------------------------------
    def read(self, sock: socket.socket) -> list[bytes]:
        """Read what is waiting on `sock`; returns raw byte chunks for the vehicle's parser."""
        chunks: list[bytes] = []
        if sock is self.server:
            try:
                c, _ = sock.accept()
            except OSError:
                return chunks
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients.append(c)
            self.new_peer = True
            return chunks
        if sock is self.udp:
            for _ in range(64):
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    # ICMP port unreachable from a client that went away, and the like.
                    break
                peer = (addr[0], addr[1])
                if peer != self.udp_peer:
                    self.new_peer = True
                self.udp_peer = peer
                chunks.append(data)
            return chunks
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return chunks
        except OSError:
            data = b""
        if not data:
            self._drop_client(sock)
        else:
            chunks.append(data)
        return chunks

    def admit(self, now: float, msg: object) -> bool:
        """Inbound faults for one parsed message: True = handle now; queued messages come via due_in."""
        delay = self.faults.verdict(now)
        if delay is None:
            self.stats.dropped_in += 1
            return False
        self.stats.received += 1
        if delay <= 0:
            return True
        self._seq += 1
        heapq.heappush(self._in_q, (now + delay, self._seq, msg))
        return False

    def due_in(self, now: float) -> list[object]:
        """Delayed inbound messages whose time has come."""
        out = []
        while self._in_q and self._in_q[0][0] <= now:
            out.append(heapq.heappop(self._in_q)[2])
        return out

    # -- sending ----------------------------------------------------------------------------------
    def send(self, now: float, buf: bytes) -> None:
        """Send one MAVLink packet through the faults."""
        delay = self.faults.verdict(now)
        if delay is None:
            self.stats.dropped_out += 1
            return
        if delay <= 0:
            self._transmit(buf)
        else:
            self._seq += 1
            heapq.heappush(self._out_q, (now + delay, self._seq, buf))

    def flush_due(self, now: float) -> None:
        """Put delayed outgoing packets whose time has come on the wire."""
        while self._out_q and self._out_q[0][0] <= now:
            self._transmit(heapq.heappop(self._out_q)[2])

    def next_deadline(self) -> float | None:
        """Monotonic time of the next delayed packet, if any."""
        t = [q[0][0] for q in (self._out_q, self._in_q) if q]
        return min(t) if t else None

    def _transmit(self, buf: bytes) -> None:
        self.stats.sent += 1
        if self.udp is not None:
            try:
                self.udp.sendto(buf, self.udp_dest)
                if self.udp_peer is not None and self.udp_peer != self.udp_dest:
                    self.udp.sendto(buf, self.udp_peer)
            except OSError:
                pass  # nobody listening yet, or buffer full: UDP semantics, the packet is lost
            return
        for c in list(self.clients):
            pending = self._pending.get(c)
            data = bytes(pending) + buf if pending else buf
            try:
                n = c.send(data)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self._drop_client(c)
                continue
            if n < len(data):
                rest = bytearray(data[n:])
                if len(rest) > _MAX_PENDING_BYTES:
                    self._drop_client(c)  # a client that stopped reading
                else:
                    self._pending[c] = rest
            else:
                self._pending.pop(c, None)

    def _drop_client(self, c: socket.socket) -> None:
        if c in self.clients:
            self.clients.remove(c)
        self._pending.pop(c, None)
        try:
            c.close()
        except OSError:
            pass

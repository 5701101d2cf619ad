"""The time base every room of a simulated vehicle shares."""

from __future__ import annotations


class SimClock:
    """Monotonic start, UNIX start and the time of the event being handled ("now", monotonic seconds).

    The simulator thread sets `now` before it hands a vehicle a packet, a physics step or a timer, so
    the vehicle's rooms read one time and never call the system clock themselves.
    """

    def __init__(self, t0_mono: float, t0_unix: float) -> None:
        self.t0_mono = t0_mono
        self.t0_unix = t0_unix
        self.now = t0_mono

    def since_start_s(self, now: float) -> float:
        """Seconds since the simulator started."""
        return now - self.t0_mono

    def unix_s(self, now: float) -> float:
        """UNIX seconds at monotonic time `now`."""
        return self.t0_unix + (now - self.t0_mono)

    def boot_ms(self, now: float) -> int:
        """time_boot_ms of MAVLink messages (wraps at 2^32 like ArduPilot's)."""
        return int((now - self.t0_mono) * 1000.0) & 0xFFFFFFFF

    def time_us(self, now: float) -> int:
        """Microseconds since boot: TimeUS of DataFlash records, time_usec of MAVLink messages."""
        return int((now - self.t0_mono) * 1e6)

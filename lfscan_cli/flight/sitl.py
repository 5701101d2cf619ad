"""Two real ArduPilot SITL copters (`arducopter` binary) as a drop-in for the embedded simulator.

Instance i (0 and 1 of the pair) runs in its own working folder with a free SITL instance number
`-I N` (its MAVLink TCP port 5760 + 10 N, its RC input UDP port 5501 + 10 N: N is picked so that
these are free, so that several flights can run side by side), `--sysid i+1`, `--model x` (the
X-frame physics, matching FRAME_TYPE 1), a home on its launch column of the world (ground altitude
from the world's terrain) and the defaults file lfscan writes (`lfscan.parm`: what a bare SITL needs
to arm, as ArduPilot's own `Tools/autotest/default_params/copter.parm` sets it, plus lfscan's frame,
battery monitor, GCS failsafe and speeds). lfscan connects with tcpout and flies them with the same
code as the embedded simulator. The exact command of each instance is written to its folder as
`command.txt`, its process id as `pid`; the binary's output goes to `arducopter.log` there.
"""

from __future__ import annotations

import contextlib
import fcntl
import shlex
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pymap3d

from lfscan_cli.errors import FlightError
from lfscan_cli.world import World, formation_offset_vox

# What a bare ArduCopter SITL needs before it arms and flies like sim_vehicle.py's copters: the
# accelerometer calibration ("3D Accel calibration needed" otherwise), compass offsets matching the
# simulated magnetometer's, RC ranges (the throttle failsafe reads RC3), the hover throttle and the
# battery voltage range of the simulated battery. Values as ArduPilot's SITL copter defaults have them.
SITL_BARE_PARAMS: dict[str, float] = {
    **{f"INS_ACC{k}OFFS_{ax}": 0.001 for k in ("", "2") for ax in "XYZ"},
    **{f"INS_ACC{k}SCAL_{ax}": 1.001 for k in ("", "2") for ax in "XYZ"},
    **{f"INS_ACC3OFFS_{ax}": 0.0 for ax in "XYZ"},
    **{f"INS_ACC3SCAL_{ax}": 1.0 for ax in "XYZ"},
    **{f"COMPASS_OFS{k}_{ax}": v for k in ("", "2", "3") for ax, v in zip("XYZ", (5, 13, -18), strict=True)},
    **{f"RC{i}_{f}": v for i in range(1, 9) for f, v in (("MIN", 1000), ("MAX", 2000), ("TRIM", 1500))},
    "FS_THR_ENABLE": 1,
    "SIM_BARO_RND": 0,
    "ATC_RAT_YAW_P": 0.3,
    "ATC_RAT_YAW_I": 0.02,
    "MOT_THST_EXPO": 0.65,
    "MOT_THST_HOVER": 0.39,
    "MOT_BAT_VOLT_MIN": 9.6,
    "MOT_BAT_VOLT_MAX": 12.8,
}

# lfscan's own settings on top (the system id comes from --sysid: MAV_SYSID on ArduCopter 4.7,
# SYSID_THISMAV before; naming it here would be skipped silently by the firmware that lacks it).
SITL_LFSCAN_PARAMS: dict[str, float] = {
    "FRAME_CLASS": 1,  # quad
    "FRAME_TYPE": 1,  # X (the physics model is --model x to match)
    "BATT_MONITOR": 4,  # voltage and current, so SYS_STATUS reports the remaining charge
    "FS_GCS_ENABLE": 1,  # RTL when lfscan's heartbeats stop (FS_GCS_TIMEOUT, 5 s): a killed lfscan
    "RTL_ALT": 1500,
    "WPNAV_SPEED": 500,
}

SITL_DEFAULT_PARAMS: dict[str, float] = {**SITL_BARE_PARAMS, **SITL_LFSCAN_PARAMS}
"""Everything lfscan's `lfscan.parm` sets on a SITL instance."""

SITL_TCP_BASE = 5760
SITL_RC_IN_BASE = 5501
SITL_IRLOCK_BASE = 9005
MAX_INSTANCE = 90


def instance_ports(instance: int) -> dict[str, int]:
    """The ports a SITL instance opens (each + 10 per instance): MAVLink TCP on SERIAL0..2, RC input UDP."""
    k = 10 * int(instance)
    return {
        "tcp0": SITL_TCP_BASE + k,
        "tcp1": SITL_TCP_BASE + 2 + k,
        "tcp2": SITL_TCP_BASE + 3 + k,
        "rc_in": SITL_RC_IN_BASE + k,
        "irlock": SITL_IRLOCK_BASE + k,
    }


def _port_free(kind: int, port: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def instance_free(instance: int) -> bool:
    """Whether every port of SITL instance `instance` can be bound now."""
    p = instance_ports(instance)
    tcp = all(_port_free(socket.SOCK_STREAM, p[k]) for k in ("tcp0", "tcp1", "tcp2"))
    return tcp and all(_port_free(socket.SOCK_DGRAM, p[k]) for k in ("rc_in", "irlock"))


def free_instances(count: int, start: int = 0, avoid: set[int] | None = None) -> list[int]:
    """`count` SITL instance numbers whose ports are free now (FlightError when there are not enough)."""
    out: list[int] = []
    for i in range(start, MAX_INSTANCE):
        if avoid and i in avoid:
            continue
        if instance_free(i):
            out.append(i)
            if len(out) == count:
                return out
    raise FlightError(f"no {count} free ArduPilot SITL instance numbers (ports 5760 + 10 N busy)")


PORTS_LOCK = Path(tempfile.gettempdir()) / "lfscan-sitl-ports.lock"


@contextlib.contextmanager
def claimed_instances(count: int, start: int = 0, bind_wait_s: float = 5.0) -> Iterator[list[int]]:
    """Free instance numbers, held under a machine-wide lock until the caller's SITLs bind them.

    Two lfscan runs starting SITL at once would otherwise both see the same ports free. The caller
    starts its processes inside the block; on leaving, the lock is kept until every claimed
    instance's ports are taken (or `bind_wait_s` passed), so the next run sees them busy.
    """
    with PORTS_LOCK.open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            inst = free_instances(count, start)
            yield inst
            deadline = time.monotonic() + bind_wait_s
            while time.monotonic() < deadline and any(instance_free(i) for i in inst):
                time.sleep(0.05)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def write_parm(path: Path, params: dict[str, float]) -> None:
    """A defaults file as ArduPilot reads it: one `NAME VALUE` per line."""
    path.write_text("".join(f"{k} {v:g}\n" for k, v in params.items()))


def sitl_command(
    binary: str, instance: int, home: str, defaults: Path, sysid: int | None = None
) -> list[str]:
    """The argv of SITL instance `instance` (system id `sysid`, default instance + 1)."""
    return [
        str(binary),
        "--model",
        "x",
        "--home",
        home,
        "-I",
        str(instance),
        "--sysid",
        str(instance + 1 if sysid is None else sysid),
        "--defaults",
        str(defaults),
        "--speedup",
        "1",
    ]


class SitlProcess:
    """One `arducopter` SITL process in its own folder; `stop()` ends it (terminate, then kill)."""

    def __init__(
        self,
        binary: str,
        workdir: Path,
        *,
        instance: int,
        sysid: int,
        home: str,
        params: dict[str, float] | None = None,
    ) -> None:
        b = Path(binary)
        if not b.is_file():
            raise FlightError(f"no arducopter binary at {binary}")
        self.binary = str(b.resolve())
        self.workdir = Path(workdir)
        self.instance = int(instance)
        self.sysid = int(sysid)
        self.home = home
        self.params = dict(SITL_DEFAULT_PARAMS if params is None else params)
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"tcpout://127.0.0.1:{instance_ports(self.instance)['tcp0']}"

    def start(self) -> None:
        d = self.workdir.resolve()
        d.mkdir(parents=True, exist_ok=True)
        parm = d / "lfscan.parm"
        write_parm(parm, self.params)
        cmd = sitl_command(self.binary, self.instance, self.home, parm, self.sysid)
        (d / "command.txt").write_text(shlex.join(cmd) + "\n")
        log = open(d / "arducopter.log", "wb")  # noqa: SIM115 - owned by the process
        try:
            # Its own session: a Ctrl-C on lfscan's terminal is lfscan's to handle (it lands the
            # vehicles first), not a signal that kills the autopilot mid-air.
            self.proc = subprocess.Popen(
                cmd,
                cwd=d,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        except OSError as e:
            raise FlightError(f"cannot start {self.binary}: {e.strerror or e}") from None
        finally:
            log.close()
        (d / "pid").write_text(f"{self.proc.pid}\n")

    def check_started(self, wait_s: float = 0.5) -> None:
        """A binary that cannot start at all dies at once: FlightError naming its log."""
        if self.proc is None:
            return
        try:
            code = self.proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            return
        raise FlightError(
            f"arducopter instance {self.instance} exited with code {code} (see {self.workdir / 'arducopter.log'})"
        )

    def stop(self) -> None:
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5.0)
        self.proc = None
        try:
            (self.workdir / "pid").unlink()
        except OSError:
            pass


class ArduCopterPair:
    """Start two `arducopter` SITL processes for the launch plan; a context manager that stops them.

    `instances` None picks two free SITL instance numbers at `__enter__`.
    """

    def __init__(
        self,
        binary: str,
        world: World,
        launch: Any,
        spacing_vox: int,
        workdir: Path,
        *,
        instances: tuple[int, int] | None = None,
        params: dict[str, float] | None = None,
    ) -> None:
        b = Path(binary)
        if not b.exists():
            raise FlightError(f"no arducopter binary at {binary}")
        self.binary = str(b.resolve())
        self.world = world
        self.launch = launch
        self.spacing_vox = spacing_vox
        self.workdir = Path(workdir)
        self.instances = instances
        self.params = params
        self.vehicles: list[SitlProcess] = []

    @property
    def procs(self) -> list[subprocess.Popen]:
        return [v.proc for v in self.vehicles if v.proc is not None]

    def home_columns(self) -> list[tuple[int, int]]:
        """(north, east) voxel columns of the two instances' homes: the launch column and the formation's."""
        lv = self.launch.leader_vox
        dn, de = (int(x) for x in formation_offset_vox(self.launch.bearing_idx, self.spacing_vox))
        return [(int(lv[0]), int(lv[1])), (int(lv[0]) + dn, int(lv[1]) + de)]

    def ground_up_m(self) -> list[float]:
        """Each instance's ground (its home's altitude) in metres above the world origin.

        ArduPilot SITL has no terrain: its ground is a flat plane at the home altitude, everywhere. Where
        the world's terrain is lower than the homes, a voxel that is free in the world is under the
        SITL's ground (see `sitl_safety`)."""
        top = self.world.ground_top_vox()
        return [float(top[n, e]) * self.world.voxel_m for n, e in self.home_columns()]

    def homes(self) -> list[str]:
        """--home values 'lat,lon,alt,heading' of the two instances (ground AMSL from the world)."""
        v = self.world.voxel_m
        out = []
        for (n, e), ground_up in zip(self.home_columns(), self.ground_up_m(), strict=True):
            lat, lon, alt = pymap3d.ned2geodetic(
                (n + 0.5) * v, (e + 0.5) * v, -ground_up, *self.world.origin_lla
            )
            out.append(f"{lat:.7f},{lon:.7f},{alt:.2f},0")
        return out

    def connection_urls(self) -> list[str]:
        inst = self.instances or (0, 1)
        return [f"tcpout://127.0.0.1:{instance_ports(i)['tcp0']}" for i in inst]

    def __enter__(self) -> ArduCopterPair:
        try:
            with contextlib.ExitStack() as claim:
                if self.instances is None:
                    a, b = claim.enter_context(claimed_instances(2))
                    self.instances = (a, b)
                for i, (inst, home) in enumerate(zip(self.instances, self.homes(), strict=True)):
                    veh = SitlProcess(
                        self.binary, self.workdir / f"instance{i}", instance=inst, sysid=i + 1, home=home,
                        params=self.params,
                    )  # fmt: skip
                    veh.start()
                    self.vehicles.append(veh)
            for veh in self.vehicles:
                veh.check_started()
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        for v in self.vehicles:
            if v.proc is not None and v.proc.poll() is None:
                v.proc.terminate()
        for v in self.vehicles:
            v.stop()
        self.vehicles = []


def sitl_safety(safety: Any, ground_up_m: list[float], voxel_m: float) -> Any:
    """The SafetyConfig for ArduPilot SITL: no target below the SITL's flat ground (the higher of the
    two homes) plus a quarter voxel, so the lowest voxel above that ground (centre half a voxel up)
    stays flyable and the one below it is refused (a policy that flies low, such as policies/plume,
    would otherwise descend into the SITL's ground over lower terrain and land there)."""
    import dataclasses

    from lfscan_cli.flight.safety import SafetyConfig

    cfg = safety or SafetyConfig()
    floor_m = max(ground_up_m) + 0.25 * float(voxel_m)
    own = voxel_m if cfg.min_up_m is None else float(cfg.min_up_m)
    return dataclasses.replace(cfg, min_up_m=max(own, floor_m))


def floor_vox(min_up_m: float, voxel_m: float) -> int:
    """The lowest up index whose voxel centre is at or above `min_up_m` (with the shield's send
    tolerance): the voxels below it are ground for the policy's state in a SITL flight."""
    import math

    from lfscan_cli.flight.safety import SEND_TOL_M

    return max(0, math.ceil((float(min_up_m) + SEND_TOL_M) / float(voxel_m) - 0.5))

"""Two real ArduPilot SITL copters (`arducopter` binary) as a drop-in for the embedded simulator.

Instance i (0 and 1) runs in its own working folder with `-I i` (TCP 5760 + 10 i), `--sysid i+1`,
`--model quad`, a home on its launch column of the world (ground altitude from the world's terrain)
and a small defaults file (frame, system id, battery monitor). lfscan connects with tcpout and flies
them with the same code as the embedded simulator. The exact command of each instance is written to
its folder as `command.txt`; the binary's output goes to `arducopter.log` there.
"""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path
from typing import Any

import pymap3d

from lfscan_cli.errors import FlightError
from lfscan_cli.world import World, formation_offset_vox

# Parameters every instance starts from; the rest are ArduCopter's defaults.
SITL_DEFAULT_PARAMS: dict[str, float] = {
    "FRAME_CLASS": 1,  # quad
    "FRAME_TYPE": 1,  # X
    "BATT_MONITOR": 4,  # voltage and current, so SYS_STATUS reports the remaining charge
    "FS_GCS_ENABLE": 0,  # lfscan handles link loss itself; set 1 on real vehicles
    "RTL_ALT": 1500,
    "WPNAV_SPEED": 500,
}


def sitl_command(binary: str, instance: int, home: str, defaults: Path) -> list[str]:
    """The argv of SITL instance `instance` (0-based; system id instance + 1)."""
    return [
        str(binary),
        "--model",
        "quad",
        "--home",
        home,
        "-I",
        str(instance),
        "--sysid",
        str(instance + 1),
        "--defaults",
        str(defaults),
        "--speedup",
        "1",
    ]


class ArduCopterPair:
    """Start two `arducopter` SITL processes for the launch plan; a context manager that stops them."""

    def __init__(self, binary: str, world: World, launch: Any, spacing_vox: int, workdir: Path) -> None:
        b = Path(binary)
        if not b.exists():
            raise FlightError(f"no arducopter binary at {binary}")
        self.binary = str(b.resolve())
        self.world = world
        self.launch = launch
        self.spacing_vox = spacing_vox
        self.workdir = Path(workdir)
        self.procs: list[subprocess.Popen] = []

    def homes(self) -> list[str]:
        """--home values 'lat,lon,alt,heading' of the two instances (ground AMSL from the world)."""
        v = self.world.voxel_m
        top = self.world.ground_top_vox()
        lv = self.launch.leader_vox
        dn, de = (int(x) for x in formation_offset_vox(self.launch.bearing_idx, self.spacing_vox))
        out = []
        for n, e in ((int(lv[0]), int(lv[1])), (int(lv[0]) + dn, int(lv[1]) + de)):
            ground_up = float(top[n, e]) * v
            lat, lon, alt = pymap3d.ned2geodetic(
                (n + 0.5) * v, (e + 0.5) * v, -ground_up, *self.world.origin_lla
            )
            out.append(f"{lat:.7f},{lon:.7f},{alt:.2f},0")
        return out

    def connection_urls(self) -> list[str]:
        return [f"tcpout://127.0.0.1:{5760 + 10 * i}" for i in range(2)]

    def __enter__(self) -> ArduCopterPair:
        try:
            for i, home in enumerate(self.homes()):
                d = self.workdir / f"instance{i}"
                d.mkdir(parents=True, exist_ok=True)
                parm = d / "lfscan.parm"
                params = {**SITL_DEFAULT_PARAMS, "SYSID_THISMAV": i + 1}
                parm.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
                cmd = sitl_command(self.binary, i, home, parm)
                (d / "command.txt").write_text(shlex.join(cmd) + "\n")
                log = open(d / "arducopter.log", "wb")  # noqa: SIM115 - owned by the process
                try:
                    proc = subprocess.Popen(
                        cmd, cwd=d, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
                    )
                except OSError as e:
                    log.close()
                    raise FlightError(f"cannot start {self.binary}: {e.strerror or e}") from None
                self.procs.append(proc)
            # A binary that cannot start at all dies at once; report that rather than a connect timeout.
            for i, p in enumerate(self.procs):
                try:
                    code = p.wait(timeout=0.5)
                except subprocess.TimeoutExpired:
                    continue
                raise FlightError(
                    f"arducopter instance {i} exited with code {code} "
                    f"(see {self.workdir / f'instance{i}' / 'arducopter.log'})"
                )
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
        self.procs = []

"""Fixtures for flight tests: a small world and environment, fast simulator settings, free ports."""

from __future__ import annotations

import random
import socket
from pathlib import Path

import pytest

# A 12 x 12 x 8 world of 3 m voxels, formation spacing 2: small enough that a whole mission with
# takeoff and landing takes 15-25 s of real time.
SMALL_TOML = """
[flight]
max_steps = {steps}
step_timeout_s = 20.0
land_timeout_s = 90.0
follower_mode = "{mode}"

[env]
window_vox = 5
spacing_vox = 2
coarse_blocks = [2, 2, 2]

[env.world]
size_n_vox = 12
size_e_vox = 12
size_u_vox = 8
voxel_m = 3.0
hill_height_vox = 2.0
tree_density = 0.02
building_density = 0.0
clear_top_vox = 3

[sim]
udp_port_base = {port}
speed_m_s = 8.0
speed_up_m_s = 6.0
speed_down_m_s = 6.0
accel_m_s2 = 6.0
accel_z_m_s2 = 6.0
land_speed_m_s = 3.0
land_alt_low_m = 2.0
rtl_loiter_s = 0.0
land_disarm_s = 0.3
gps_warmup_s = 0.5
wind_gust_m_s = 0.05
"""

FAST_SIM = {
    "speed_m_s": 8.0,
    "speed_up_m_s": 6.0,
    "speed_down_m_s": 6.0,
    "accel_m_s2": 6.0,
    "accel_z_m_s2": 6.0,
    "land_speed_m_s": 3.0,
    "land_alt_low_m": 2.0,
    "rtl_loiter_s": 0.0,
    "land_disarm_s": 0.3,
    "gps_warmup_s": 0.5,
    # Calm air: RTL waits for the vehicle to be still over home before it descends.
    "wind_gust_m_s": 0.05,
}


def free_udp_pair() -> int:
    """A port P with P and P + 1 free for UDP (the two simulated vehicles), away from 14540 and below
    the kernel's ephemeral range (32768+), so that no socket opened meanwhile (a relay's MAVSDK port,
    another worker's) is handed the same port before the flight binds it."""
    rng = random.Random()
    for _ in range(200):
        p = rng.randrange(20000, 32000)
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            a.bind(("0.0.0.0", p))
            b.bind(("0.0.0.0", p + 1))
            return p
        except OSError:
            continue
        finally:
            a.close()
            b.close()
    raise RuntimeError("no free UDP port pair")


@pytest.fixture
def small_toml(tmp_path: Path):
    def make(steps: int = 3, mode: str = "predictive") -> Path:
        p = tmp_path / f"flight-{steps}-{mode}.toml"
        p.write_text(SMALL_TOML.format(steps=steps, mode=mode, port=free_udp_pair()))
        return p

    return make


@pytest.fixture
def small_inputs():
    """(FlightInputs, EnvConfig) for the small world with the greedy baseline."""
    from lfscan_cli.env.config import EnvConfig
    from lfscan_cli.flight.fly import FlightInputs
    from lfscan_cli.rl.policy import make_baseline
    from lfscan_cli.world import WorldConfig, generate_world

    wc = WorldConfig(
        size_n_vox=12, size_e_vox=12, size_u_vox=8, voxel_m=3.0, hill_height_vox=2.0, tree_density=0.02,
        building_density=0.0, clear_top_vox=3,
    )  # fmt: skip
    ec = EnvConfig(world=wc, window_vox=5, spacing_vox=2, coarse_blocks=(2, 2, 2))
    world = generate_world(wc, 0)
    return FlightInputs(world, ec, make_baseline("greedy", ec, 0), {"policy": "baseline:greedy"}), ec

"""ArduCopter parameters of a simulated vehicle: names, MAVLink types and the defaults from SimConfig."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim.config import SimConfig

REAL32 = mav.MAV_PARAM_TYPE_REAL32
INT8 = mav.MAV_PARAM_TYPE_INT8
INT16 = mav.MAV_PARAM_TYPE_INT16
INT32 = mav.MAV_PARAM_TYPE_INT32


def default_params(config: SimConfig, sysid: int) -> dict[str, tuple[float, int]]:
    """Parameter name -> (value, MAV_PARAM_TYPE) in ArduCopter's units (cm, cm/s, ms, mAh)."""
    p: dict[str, tuple[float, int]] = {
        "SYSID_THISMAV": (float(sysid), INT16),
        "SYSID_MYGCS": (255.0, INT16),
        "FRAME_CLASS": (1.0, INT8),
        "FRAME_TYPE": (1.0, INT8),
        "WPNAV_SPEED": (config.speed_m_s * 100.0, REAL32),
        "WPNAV_SPEED_UP": (config.speed_up_m_s * 100.0, REAL32),
        "WPNAV_SPEED_DN": (config.speed_down_m_s * 100.0, REAL32),
        "WPNAV_ACCEL": (config.accel_m_s2 * 100.0, REAL32),
        "WPNAV_ACCEL_Z": (config.accel_z_m_s2 * 100.0, REAL32),
        "WPNAV_RADIUS": (200.0, REAL32),
        "PSC_POSXY_P": (config.pos_gain_xy, REAL32),
        "PSC_POSZ_P": (config.pos_gain_z, REAL32),
        "PILOT_SPEED_UP": (config.speed_up_m_s * 100.0, INT16),
        "PILOT_SPEED_DN": (config.speed_down_m_s * 100.0, INT16),
        "PILOT_TKOFF_ALT": (0.0, REAL32),
        "LAND_SPEED": (config.land_speed_m_s * 100.0, INT16),
        "LAND_SPEED_HIGH": (0.0, INT16),
        "LAND_ALT_LOW": (config.land_alt_low_m * 100.0, INT16),
        "RTL_ALT": (config.rtl_alt_m * 100.0, INT32),
        "RTL_ALT_FINAL": (0.0, INT32),
        "RTL_SPEED": (0.0, INT16),
        "RTL_LOIT_TIME": (config.rtl_loiter_s * 1000.0, INT32),
        "RTL_CLIMB_MIN": (0.0, INT16),
        "DISARM_DELAY": (config.disarm_delay_s, INT8),
        "ARMING_CHECK": (1.0, INT32),
        "BATT_MONITOR": (4.0, INT8),
        "BATT_CAPACITY": (config.battery_capacity_mah, INT32),
        "BATT_LOW_MAH": (config.battery_capacity_mah * config.battery_low_frac, REAL32),
        "BATT_CRT_MAH": (config.battery_capacity_mah * config.battery_critical_frac, REAL32),
        "BATT_FS_LOW_ACT": (2.0, INT8),
        "BATT_FS_CRT_ACT": (1.0, INT8),
        "FENCE_ENABLE": (0.0, INT8),
        "FENCE_TYPE": (7.0, INT8),
        "FENCE_ACTION": (1.0, INT8),
        "FENCE_ALT_MAX": (100.0, REAL32),
        "FENCE_RADIUS": (300.0, REAL32),
        "FENCE_MARGIN": (2.0, REAL32),
        "FS_GCS_ENABLE": (float(config.fs_gcs_enable), INT8),
        "FS_GCS_TIMEOUT": (config.fs_gcs_timeout_s, REAL32),
        "FS_EKF_ACTION": (1.0, INT8),
        "GPS_TYPE": (1.0, INT8),
        "EK3_ENABLE": (1.0, INT8),
        "AHRS_EKF_TYPE": (3.0, INT8),
        "LOG_BITMASK": (176126.0, INT32),
        "SR0_POSITION": (config.rate_hz("GLOBAL_POSITION_INT"), INT16),
        "SIM_SPEEDUP": (1.0, REAL32),
        "SIM_WIND_TURB": (config.wind_gust_m_s, REAL32),
    }
    return p


class ParamStore:
    """The parameters of one vehicle: values with their MAVLink types, in a fixed order (the index)."""

    def __init__(self, values: dict[str, tuple[float, int]]) -> None:
        self.values = dict(values)
        self.names = list(self.values)

    def set(self, name: str, value: float) -> float:
        """Store a new value (integers rounded, as ArduPilot stores them); returns what was stored."""
        _, t = self.values[name]
        if t != REAL32:
            value = float(int(round(value)))
        self.values[name] = (value, t)
        return value

    def plain(self) -> dict[str, float]:
        """Name -> value."""
        return {k: v for k, (v, _t) in self.values.items()}

"""The one config convention (lfscan_cli/config.py): ranges beside fields, strict loading, one-line errors."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import pytest

from lfscan_cli.config import ConfigFieldError, check, from_dict, invalid, setting, unranged_numbers
from lfscan_cli.env import EnvConfig
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.network import NetworkConfig
from lfscan_cli.rl.ppo import PPOConfig, TrainSettings
from lfscan_cli.rl.sweep import SweepConfig
from lfscan_cli.world.grid import WorldConfig


@dataclass
class _Demo:
    TABLE: ClassVar[str] = "demo"

    rate_hz: float = setting(10.0, gt=0.0, le=100.0)
    """A rate."""
    count: int = setting(3, ge=1, le=9)
    """A count."""
    pair: tuple[float, float] = setting((0.5, 0.5), ge=0.0, le=1.0)
    """Two fractions."""
    maybe: float | None = setting(None, ge=0.0)
    """Optional."""

    def __post_init__(self) -> None:
        check(self)
        if self.count == 7:
            raise invalid(self, "count", "must not be 7")


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"rate_hz": math.nan}, "demo.rate_hz must be a finite number in (0, 100], got nan"),
        ({"rate_hz": math.inf}, "demo.rate_hz must be a finite number in (0, 100], got inf"),
        ({"rate_hz": 0.0}, "demo.rate_hz must be a finite number in (0, 100], got 0.0"),
        ({"rate_hz": 1e9}, "in (0, 100], got 1000000000.0"),
        ({"rate_hz": "fast"}, "demo.rate_hz must be a number in (0, 100], got 'fast'"),
        ({"count": 0}, "demo.count must be an integer in [1, 9], got 0"),
        ({"count": 1e308}, "demo.count must be an integer in [1, 9]"),
        ({"count": 2.5}, "demo.count must be an integer in [1, 9], got 2.5"),
        ({"count": True}, "demo.count must be an integer"),
        ({"count": 7}, "demo.count must not be 7"),
        ({"pair": [0.5, 2.0]}, "demo.pair must be a finite number in [0, 1], got 2.0"),
        ({"pair": [0.5]}, "demo.pair must have 2 items"),
        ({"maybe": -1.0}, "demo.maybe must be a finite number in >= 0"),
        ({"bogus": 1}, "unknown key(s) in [demo]: bogus"),
    ],
)
def test_bad_values_are_one_line_errors_naming_key_and_range(table, needle) -> None:
    with pytest.raises(ConfigError) as e:
        from_dict(_Demo, table)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_the_table_name_follows_where_it_was_read() -> None:
    with pytest.raises(ConfigFieldError) as e:
        from_dict(_Demo, {"count": 0}, where="policy.demo")
    assert str(e.value).startswith("policy.demo.count ")
    # Constructed directly: named after the class's table, and still a ValueError for old callers.
    with pytest.raises(ValueError, match=r"^demo\.count"):
        _Demo(count=0)


def test_integers_for_floats_become_floats_and_lists_tuples() -> None:
    d = _Demo(rate_hz=5, pair=[0, 1])  # type: ignore[arg-type]
    assert isinstance(d.rate_hz, float) and d.pair == (0.0, 1.0)


@pytest.mark.parametrize(
    "cls", [EnvConfig, WorldConfig, NetworkConfig, PPOConfig, TrainSettings, SweepConfig]
)
def test_every_number_of_the_env_and_rl_configs_has_a_range(cls) -> None:
    assert unranged_numbers(cls) == []


@pytest.mark.parametrize(
    ("cls", "key", "value"),
    [
        (EnvConfig, "r_scan", math.nan),
        (EnvConfig, "leader_horizontal_frac_per_vox", math.inf),
        (NetworkConfig, "return_shield_steps", math.nan),
        (NetworkConfig, "depth", 1_000_000),
        (NetworkConfig, "hidden", 30_000),
        (WorldConfig, "voxel_m", 1e308),
        (PPOConfig, "target_kl", -1.0),
    ],
)
def test_the_issue_13_values_are_refused(cls, key, value) -> None:
    with pytest.raises(ConfigFieldError) as e:
        from_dict(cls, {key: value})
    assert e.value.key == key and "must be" in str(e.value)

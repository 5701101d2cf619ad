"""--json is strict JSON, a binary --config and an unwritable figure path are one-line errors."""

from __future__ import annotations

import json
import math

from lfscan_cli.cli.common import print_json
from lfscan_cli.config import load_toml
from lfscan_cli.errors import ConfigError


def _strict(text: str):
    def no_constant(name: str):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


def test_print_json_writes_null_for_nan_and_infinity(capsys) -> None:
    import numpy as np

    print_json(
        {"a": float("nan"), "b": [1.0, float("inf"), np.float64("-inf")], "c": np.array([np.nan, 2.0])}
    )
    doc = _strict(capsys.readouterr().out)
    assert doc == {"a": None, "b": [1.0, None, None], "c": [None, 2.0]}


def test_binary_config_is_a_config_error(tmp_path) -> None:
    p = tmp_path / "random.toml"
    p.write_bytes(bytes(range(128, 256)) * 4)
    try:
        load_toml(p)
    except ConfigError as e:
        assert "not UTF-8" in str(e)
    else:  # pragma: no cover - the assertion below reports it
        raise AssertionError("load_toml accepted binary bytes")


def test_binary_config_on_the_command_line_is_one_line(run_cli, tmp_path) -> None:
    p = tmp_path / "random.toml"
    p.write_bytes(b"\xbc\xff\x00" * 50)
    r = run_cli("world", "generate", "--config", p, "-o", tmp_path / "w.npz")
    assert r.code == 1 and r.err.startswith("lfscan: error:") and "internal" not in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_unwritable_figure_path_is_one_line(run_cli, tmp_path) -> None:
    # A training run folder with a tiny metrics file; the figure goes below a regular file.
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text(
        "episode,env_steps,reward,coverage,length,collisions,returned\n"
        + "".join(f"{i},{10 * i},{math.sin(i)},{i / 50},10,0,1\n" for i in range(1, 30))
    )
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run_cli("plot", "training", run, "-o", blocker / "sub" / "curve.png")
    assert r.code == 1, r.err
    assert r.err.startswith("lfscan: error:") and "internal" not in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_means_and_intervals_are_formatted_alike() -> None:
    from lfscan_cli.cli.common import fmt_mean_ci

    assert fmt_mean_ci(1099.533, 1082.1, 1117.2) == ("1,100", "[1,082, 1,117]")
    assert fmt_mean_ci(0.08977, 0.08911, 0.09043) == ("0.0898", "[0.0891, 0.0904]")
    assert fmt_mean_ci(294.04, 292.7, 295.4) == ("294.0", "[292.7, 295.4]")
    assert fmt_mean_ci(0.0, 0.0, 0.0) == ("0.00", "[0.00, 0.00]")
    assert fmt_mean_ci(float("nan"), float("nan"), float("nan")) == ("-", "[-, -]")

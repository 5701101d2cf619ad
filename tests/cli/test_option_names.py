"""Option names carry units (old names still work), and errors name the option the user typed."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize(
    ("opt", "value", "named"),
    [
        ("--resample-dt-s", "nan", "--resample-dt-s"),
        ("--resample-dt", "nan", "--resample-dt-s"),
        ("--max-shift-s", "-1", "--max-shift-s"),
        ("--shift-step", "0", "--shift-step-s"),
        ("--target-change-m", "-1", "--target-change-m"),
        ("--bootstrap", "100000000", "--bootstrap"),
    ],
)
def test_latency_errors_name_the_option(run_cli, tmp_path, opt, value, named) -> None:
    # Checked before any log is read: the (missing) log does not matter.
    r = run_cli("latency", tmp_path / "none.tlog", opt, value)
    assert r.code == 1 and named in r.err and "_s " not in r.err, r.err
    assert len(r.err.strip().splitlines()) == 1


def test_latency_help_shows_unit_names_with_their_aliases(run_cli) -> None:
    out = run_cli("latency", "--help").out
    for new, old in (
        ("--shift-step-s", "--shift-step"),
        ("--max-shift-s", "--max-shift"),
        ("--block-s", "--block"),
    ):
        assert f"{new}, {old} " in out

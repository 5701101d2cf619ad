"""The fuzz contract itself can fail, and the CLI's error line conventions it relies on."""

from __future__ import annotations

import pytest

from tests.fuzz.conftest import Call, check_call


@pytest.mark.parametrize(
    "call",
    [
        Call(["x"], 1, "lfscan: internal error: MemoryError: ...\n", 0.1),
        Call(["x"], 1, "lfscan: warning: a\nlfscan: error: b\n", 0.1),
        Call(["x"], 2, "lfscan: error: b\n", 0.1),
        Call(["x"], -9, "", 20.0, killed="over 20 s"),
        Call(["x"], 0, "Traceback (most recent call last):\n", 0.1),
    ],
)
def test_the_contract_rejects(call: Call) -> None:
    with pytest.raises(AssertionError):
        check_call(call)


def test_the_contract_accepts() -> None:
    check_call(Call(["x"], 1, "lfscan: error: one line\n", 0.1))
    check_call(Call(["x"], 0, "lfscan: warning: a\nlfscan: warning: b\n", 0.1))


def test_debug_hint_only_without_debug(run_cli, monkeypatch) -> None:
    import lfscan_cli.cli.logs_cmd as logs_cmd

    def boom(*a, **k):
        raise RuntimeError("bug")

    monkeypatch.setattr("lfscan_cli.logs.summary.summarize_log", boom)
    assert logs_cmd  # the command imports summarize_log at call time
    r = run_cli("logs", "x.tlog")
    assert r.code == 1 and "internal error" in r.err and "(rerun with --debug)" in r.err
    r = run_cli("--debug", "logs", "x.tlog")
    assert r.code == 1 and "Traceback" in r.err and "(rerun with --debug)" not in r.err


def test_library_warnings_are_one_line(run_cli, monkeypatch) -> None:
    import warnings

    def warn_then_fail(*a, **k):
        warnings.warn("something odd\nspread over lines", RuntimeWarning, stacklevel=1)
        from lfscan_cli.errors import LogError

        raise LogError("the error")

    monkeypatch.setattr("lfscan_cli.logs.summary.summarize_log", warn_then_fail)
    r = run_cli("logs", "x.tlog")
    assert r.err.splitlines() == [
        "lfscan: warning: something odd spread over lines",
        "lfscan: error: the error",
    ]

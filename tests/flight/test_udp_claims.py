"""Two flights starting at once get different simulator ports (claimed, not only seen free)."""

from __future__ import annotations

import subprocess
import sys

from lfscan_cli.flight.fly import free_udp_base, release_udp_ports
from tests.conftest import REPO_ROOT


def test_claimed_ports_are_skipped_by_this_and_other_processes() -> None:
    a = free_udp_base(24600, 2)
    b = free_udp_base(24600, 2)
    assert b >= a + 2  # this process: a's ports are claimed
    code = "from lfscan_cli.flight.fly import free_udp_base; print(free_udp_base(24600, 2))"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True, timeout=60
    )
    c = int(out.stdout)
    assert c not in (a, a + 1, b, b + 1) and c + 1 not in (a, a + 1, b, b + 1)  # another process too
    release_udp_ports(a, 2)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True, timeout=60
    )
    assert int(out.stdout) == a  # released: free again
    release_udp_ports(b, 2)

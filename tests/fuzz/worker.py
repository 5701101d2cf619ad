"""The fuzz suite's CLI worker: `lfscan` in a subprocess, under a memory limit, one call per line.

    python -m tests.fuzz.worker MEM_MB

Imports lfscan once (every command module, torch included), then caps its address space at what the
imports took plus MEM_MB (resource.RLIMIT_AS) and serves requests: one JSON line on stdin
(`{"args": [...]}`) -> `lfscan ARGS` through `lfscan_cli.cli.main.main` with stdout/stderr captured
-> one JSON line on stdout (`{"code", "err", "s"}`). The parent enforces the time limit by killing
the worker; anything a call allocates beyond the cap is a MemoryError inside lfscan, which the CLI
must turn into one clear line (the suite fails on "internal error").
"""

from __future__ import annotations

import contextlib
import io
import json
import resource
import sys
import time


def _vm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def main() -> None:
    mem_mb = int(sys.argv[1]) if len(sys.argv) > 1 else 2048
    import matplotlib

    matplotlib.use("Agg")
    import lfscan_cli.cli.main as cli
    import lfscan_cli.rl.policy  # noqa: F401 - torch and the policy loader, before the cap

    with contextlib.suppress(ImportError):
        import lfscan_cli.sites.importer  # noqa: F401 - GDAL/PROJ libraries, before the cap

    cap = _vm_bytes() + mem_mb * 1024 * 1024
    resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))
    out = sys.__stdout__
    out.write(json.dumps({"ready": True, "cap_bytes": cap}) + "\n")
    out.flush()
    for line in sys.stdin:
        req = json.loads(line)
        buf_out, buf_err = io.StringIO(), io.StringIO()
        t = time.perf_counter()
        with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
            try:
                code = cli.main(req["args"])
            except BaseException as e:  # noqa: BLE001 - what escapes main() is itself a finding
                code = -1
                buf_err.write(f"ESCAPED main(): {type(e).__name__}: {e}\n")
        out.write(
            json.dumps({"code": code, "err": buf_err.getvalue()[-6000:], "s": time.perf_counter() - t}) + "\n"
        )
        out.flush()


if __name__ == "__main__":
    main()

"""Every example in every `--help` runs (with a short budget), so the examples cannot rot.

Each example line (`lfscan ...` under "Example(s):") runs in-process in its own copy of a small
workspace holding what the examples name: the repository's `examples/` and `policies/`, a training
run `runs/default`, a flight run folder `runs/fly-20261213-165029`, and logs (`flight.tlog`,
`leader.bin`, `follower.bin`, `follower.tlog`, `sitl0.BIN`, `sitl1.BIN`) made by tests/logs/synth.py. The budget options
are cut down (episodes, env steps, grid, mission steps, duration) and nothing else is changed; it
must exit 0. Examples that need two real vehicles (`--leader URL`: fly, orbit, rtl), a Ray
cluster, a user's ArduPilot build (`--sitl-binary ~/...`; tests/flight flies the real SITL) or a
user's site data (`world import`; tests/sites imports real files) cannot run here: they are parsed by the real command (every option must exist and take its
value) and the repository files they name must exist. Examples that fly (`fly --sitl`) are slow.
"""

from __future__ import annotations

import contextlib
import io
import os
import shlex
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO_ROOT

RUN_FOLDER = "runs/fly-20261213-165029"

# Budget options: the example's value is replaced by this one (and nothing else is touched).
BUDGET = {
    "train": {"--episodes": "3", "--env-steps": "256"},
    "eval": {"--episodes": "2"},
    "sweep": {
        "--budget-episodes": "2",
        "--budget-env-steps": "128",
        "--eval-episodes": "2",
        "--workers": "1",
        "--gammas": "0.9",
        "--lrs": "1e-3",
        "--depths": "2",
    },
    "fly": {"--max-steps": "1"},
    "sim": {"--duration-s": "1"},
    "latency": {"--bootstrap": "50"},
}
# Added when the example does not give the option (the command's default would be a long run).
ADD = {
    "train": {"--episodes": "3"},
    "eval": {"--episodes": "2"},
    "sweep": {
        "--budget-episodes": "2",
        "--eval-episodes": "2",
        "--workers": "1",
        "--gammas": "0.9",
        "--lrs": "1e-3",
        "--depths": "2",
    },
    "fly": {"--max-steps": "1"},
    "sim": {"--duration-s": "1"},
    "latency": {"--bootstrap": "50"},
}
EXCLUSIVE = {"--episodes": "--env-steps", "--budget-episodes": "--budget-env-steps"}


def _leaf_paths() -> list[tuple[str, ...]]:
    from lfscan_cli.cli.help_conventions import command
    from lfscan_cli.cli.main import app

    out: list[tuple[str, ...]] = []

    def walk(c, path: tuple[str, ...]) -> None:
        subs = getattr(c, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, (*path, name))
        else:
            out.append(path)

    walk(command(app), ())
    return out


def help_text(path: tuple[str, ...]) -> str:
    from lfscan_cli.cli.main import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main([*path, "--help"])
    assert code == 0
    return buf.getvalue()


def examples_in(text: str) -> list[str]:
    """The `lfscan ...` lines of the Example(s) blocks of a help text (comments after # cut)."""
    found: list[str] = []
    inside = False
    joined: list[str] = []
    for line in text.splitlines():  # a line ending in a backslash continues on the next one
        if joined and joined[-1].endswith("\\"):
            joined[-1] = joined[-1][:-1].rstrip() + " " + line.strip()
        else:
            joined.append(line)
    for line in joined:
        s = line.strip()
        if s in ("Example:", "Examples:"):
            inside = True
            continue
        if inside and not s:
            inside = False
        if inside and s.startswith("lfscan "):
            found.append(s.split(" #", 1)[0].strip())
    return found


def _all_examples() -> list[tuple[tuple[str, ...], str]]:
    return [(p, ex) for p in _leaf_paths() for ex in examples_in(help_text(p))]


EXAMPLES = _all_examples()


def _kind(args: list[str]) -> str:
    cmd = args[0]
    if cmd in ("orbit", "rtl", "signing") or (cmd == "fly" and "--sitl" not in args):
        return "vehicles"
    if "--backend" in args and args[args.index("--backend") + 1] == "ray":
        return "ray"
    if args[:2] == ["world", "import"]:  # the user's site data; tests/sites imports real files
        return "site-data"
    if "--sitl-binary" in args:  # a user's path to ArduPilot; tests/flight flies the real SITL
        return "sitl-binary"
    if cmd == "fly":
        return "flight"
    return "run"


# Runs that stay long even on the budget (measured): the shipped config builds its 1024-world pool
# (18 s); gas flux reconstructs the plume on the full world and has no budget option (61 s). An
# entry ending in a space matches every example that starts with it.
SLOW_EXAMPLES = (
    "lfscan sweep --budget-env-steps 200000 --workers 2 --config policies/default/train.toml",
    "lfscan train --env-steps 1000000 --out runs/default",  # the fast preset: the same 1024 worlds
    "lfscan gas flux ",
)


def _params(id_: str, kind: str):
    slow = kind == "flight" or any(id_ == p or (p.endswith(" ") and id_.startswith(p)) for p in SLOW_EXAMPLES)
    marks = [pytest.mark.slow] if slow else []
    return pytest.param(id_, kind, marks=marks, id=id_)


def _free_port(kind: int) -> int:
    for _ in range(100):
        a, b = socket.socket(socket.AF_INET, kind), socket.socket(socket.AF_INET, kind)
        try:
            a.bind(("127.0.0.1", 0))
            p = a.getsockname()[1]
            b.bind(("127.0.0.1", p + 1))
            if kind == socket.SOCK_STREAM:  # TCP vehicles sit 10 apart
                c = socket.socket(socket.AF_INET, kind)
                c.bind(("127.0.0.1", p + 10))
                c.close()
            return p
        except OSError:
            continue
        finally:
            a.close()
            b.close()
    raise RuntimeError("no free port")


def budgeted(args: list[str]) -> list[str]:
    """`args` with the budget options cut down (see BUDGET / ADD) and free ports for `sim`/`fly`."""
    cmd = args[0]
    out = list(args)
    for opt, value in BUDGET.get(cmd, {}).items():
        if opt in out:
            out[out.index(opt) + 1] = value
    for opt, value in ADD.get(cmd, {}).items():
        other = EXCLUSIVE.get(opt)
        if opt not in out and (other is None or other not in out):
            out += [opt, value]
    if cmd == "sim" and "--port-base" not in out:
        out += ["--port-base", str(_free_port(socket.SOCK_STREAM if "--tcp" in out else socket.SOCK_DGRAM))]
    return out


def _repo_paths_exist(args: list[str]) -> None:
    for a in args:
        for part in a.split(","):
            if part.startswith(("examples/", "policies/")):
                assert (REPO_ROOT / part).exists(), (
                    f"the example names {part}, which is not in the repository"
                )


def _write_logs(ws: Path) -> None:
    from tests.logs.synth import (
        T0_UNIX_S,
        TlogWriter,
        _gpi,
        make_pair,
        write_bin,
        write_pair_tlog,
        write_run_folder,
    )

    pair = make_pair(7, 0.9, duration_s=40)
    write_pair_tlog(ws / "flight.tlog", pair)
    with TlogWriter(ws / "follower.tlog") as w:  # the follower's own telemetry only
        for t, v in zip(pair.follower_t, pair.follower_vel, strict=True):
            _gpi(w, 2, float(t), int((t - T0_UNIX_S + 40.0) * 1000), v)
    # Booted when flight.tlog says (its boot offsets 12 s and 345 s), so --clock-tlog can align them.
    write_bin(ws / "leader.bin", pair.leader_t, pair.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S - 12.0)
    write_bin(ws / "follower.bin", pair.follower_t, pair.follower_vel, sysid=2, boot_unix_s=T0_UNIX_S - 345.0)
    shutil.copy(ws / "leader.bin", ws / "sitl0.BIN")  # ArduPilot SITL's own log names
    shutil.copy(ws / "follower.bin", ws / "sitl1.BIN")
    run = ws / RUN_FOLDER
    write_run_folder(run, seed=3, steps=8, orbit_steps=(2, 5))
    occ = np.zeros((10, 12, 8), dtype=bool)
    occ[:, :, :2] = True
    meas = np.zeros_like(occ)
    meas[2, 1:8, 3] = True
    t = np.linspace(0, 30, 300)
    lead = np.stack([5 + 10 * np.sin(t / 10), 3 + t, -(8 + np.sin(t))], axis=1)
    np.savez_compressed(
        run / "coverage.npz", measured=meas, occupied=occ, voxel_m=np.float64(2.0),
        origin_lla=np.array([47.0, 8.0, 400.0]), coverage=np.float64(meas.sum() / (~occ).sum()),
        leader_ned_m=lead, follower_ned_m=lead + np.array([6.0, 0.0, 0.0]),
        leader_t_unix_s=t, follower_t_unix_s=t,
    )  # fmt: skip


@pytest.fixture(scope="module")
def base_workspace(tmp_path_factory) -> Path:
    from lfscan_cli.cli.main import main

    ws = tmp_path_factory.mktemp("help-examples")
    for name in ("examples", "policies"):
        (ws / name).symlink_to(REPO_ROOT / name)
    _write_logs(ws)
    shutil.copy(REPO_ROOT / "examples" / "world.npz", ws / "world.npz")
    cwd = Path.cwd()
    os.chdir(ws)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            code = main(
                ["train", "--config", "examples/train.toml", "--episodes", "3", "--out", "runs/default"]
            )
    finally:
        os.chdir(cwd)
    assert code == 0 and (ws / "runs" / "default" / "policy").is_dir()
    return ws


def test_every_command_has_examples_and_they_are_collected() -> None:
    commands = {p for p, _ in EXAMPLES}
    missing = [" ".join(p) for p in _leaf_paths() if p not in commands]
    assert not missing, f"commands whose help shows no runnable example: {missing}"
    assert all(ex.startswith("lfscan ") and " #" not in ex for _, ex in EXAMPLES)


@pytest.mark.parametrize(("example", "kind"), [_params(ex, _kind(shlex.split(ex)[1:])) for _, ex in EXAMPLES])
def test_help_example_runs(example: str, kind: str, base_workspace: Path, tmp_path, monkeypatch, run_cli):
    args = shlex.split(example)[1:]
    _repo_paths_exist(args)
    if kind in ("vehicles", "ray", "sitl-binary", "site-data"):
        from lfscan_cli.cli.help_conventions import command
        from lfscan_cli.cli.main import app

        cmd = command(app)
        words = list(args)
        while getattr(cmd, "commands", None) and words and words[0] in cmd.commands:
            cmd = cmd.commands[words.pop(0)]
        cmd.make_context(" ".join(args[: len(args) - len(words)]), words)  # every option exists and converts
        return
    ws = tmp_path / "ws"
    shutil.copytree(base_workspace, ws, symlinks=True)
    monkeypatch.chdir(ws)
    run_args = budgeted(args)
    if args[0] == "train" and "--out" in args:
        shutil.rmtree(ws / args[args.index("--out") + 1], ignore_errors=True)  # the example makes it
    if args[0] == "fly":
        run_args = _fly_args(run_args, tmp_path)
    r = run_cli(*run_args)
    assert r.code == 0, f"`{example}` (run as `lfscan {shlex.join(run_args)}`) failed: {r.err[-800:]}"


def _fly_args(args: list[str], tmp_path: Path) -> list[str]:
    cfg = tmp_path / "fast.toml"
    cfg.write_text(f"[sim]\nudp_port_base = {_free_port(socket.SOCK_DGRAM)}\ngps_warmup_s = 0.5\n")
    return [*args, "--config", str(cfg)]


def test_examples_helpers() -> None:
    text = (
        "Usage: x\n\n  Examples:\n    lfscan a --b 1   # note\n    mavproxy.py --x\n    lfscan c \\\n"
        "      --d 2\n\nOptions:\n  lfscan no\n"
    )
    assert examples_in(text) == ["lfscan a --b 1", "lfscan c --d 2"]
    assert budgeted(["train", "--env-steps", "9999999"]) == ["train", "--env-steps", "256"]
    assert budgeted(["eval", "policies/default"]) == ["eval", "policies/default", "--episodes", "2"]

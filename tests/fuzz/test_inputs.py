"""Every kind of file a user can hand lfscan, mutated, through the CLI: it never crashes, hangs or balloons.

Each example writes one mutated input and runs the commands that read it in the fuzz worker (a
subprocess with a memory cap; each call has a time limit). The contract (conftest.check_call): exit
0 or 1, exactly one stderr line on 1, never "internal error", never over the limits.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz import mutate as mu
from tests.fuzz.conftest import EXAMPLES, ROOT, TRIED, check_call

FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[
        HealthCheck.function_scoped_fixture,
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
    ],
)
TINY_TOML = {
    "world": {"size_n_vox": 12, "size_e_vox": 12, "size_u_vox": 8},
    "env": {"window_vox": 7, "max_steps": 20, "world_pool_size": 2, "coarse_blocks": [2, 2, 2]},
}
CENTER = "47.3976,8.5451"
GEOJSON = {
    "type": "FeatureCollection",
    "features": [
        {
            "type": "Feature",
            "properties": {"height": 12.0},
            "geometry": {
                "type": "Polygon",
                "coordinates": [[[8.5450, 47.3975], [8.5453, 47.3975], [8.5453, 47.3977], [8.5450, 47.3977], [8.5450, 47.3975]]],
            },
        }
    ],
}  # fmt: skip


@pytest.fixture(scope="session")
def seeds(tmp_path_factory, cli_worker) -> dict[str, Path]:
    """Clean inputs of every kind, made once per session."""
    from lfscan_cli.world.grid import WorldConfig, generate_world, save_world
    from tests.logs.synth import T0_UNIX_S, make_pair, write_bin, write_pair_tlog, write_run_folder
    from tests.logs.synth_old import write_old_bin

    d = tmp_path_factory.mktemp("seeds")
    p = make_pair(7, 0.6, duration_s=30, rate_hz=10.0)
    s = {
        "tlog": write_pair_tlog(d / "pair.tlog", p),
        "bin": write_bin(d / "f.bin", p.follower_t, p.follower_vel, sysid=2, boot_unix_s=T0_UNIX_S - 50),
        "bin_leader": write_bin(d / "l.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S - 60),
        "bin_ac31": write_old_bin(d / "ac31.bin", "ac31"),
        "bin_text": _text_log(write_old_bin(d / "ac32.bin", "ac32"), d / "ac32.log"),
        "world": save_world(generate_world(WorldConfig(size_n_vox=12, size_e_vox=12, size_u_vox=8), seed=1), d / "w.npz"),
    }  # fmt: skip
    write_run_folder(d / "fly", seed=3, steps=4)
    s["run"] = d / "fly"
    (d / "tiny.toml").write_text(mu.to_toml(TINY_TOML))
    s["toml"] = d / "tiny.toml"
    (d / "b.geojson").write_text(json.dumps(GEOJSON))
    s["geojson"] = d / "b.geojson"
    beams = ROOT / "examples" / "gas" / "beams.csv"
    if beams.exists():  # the first 60 beams: parsing and checks, not the (slow) plume solver
        (d / "beams.csv").write_text("".join(beams.read_text().splitlines(keepends=True)[:61]))
        s["beams"] = d / "beams.csv"
    wind = ROOT / "examples" / "gas" / "wind.csv"
    if wind.exists():  # the station's first 40 readings: they cover those 60 beams
        (d / "wind.csv").write_text("".join(wind.read_text().splitlines(keepends=True)[:41]))
        s["wind"] = d / "wind.csv"
    r = cli_worker.run("train", "-c", s["toml"], "--episodes", "4", "--num-envs", "2", "-o", d / "train")
    assert r.code == 0, r.err
    s["train"], s["policy"] = d / "train", d / "train" / "policy"
    return s


def _text_log(binary: Path, out: Path) -> Path:
    from tests.logs.test_dataflash_generations import _as_text_log

    return _as_text_log(binary, out)


@pytest.fixture
def scratch():
    d = Path(tempfile.mkdtemp(prefix="lfscan-fuzz-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _fresh(scratch: Path) -> Path:
    return Path(tempfile.mkdtemp(dir=scratch))


# --- logs ----------------------------------------------------------------------------------------


@FUZZ
@given(edits=mu.EDITS)
def test_tlog(cli_worker, seeds, scratch, edits) -> None:
    TRIED["tlog"] += 1
    f = _fresh(scratch) / "m.tlog"
    f.write_bytes(mu.apply_edits(seeds["tlog"].read_bytes(), edits))
    check_call(
        cli_worker.run("latency", f, "--leader-sysid", "1", "--follower-sysid", "2", "--bootstrap", "20")
    )
    check_call(cli_worker.run("logs", f, "--json"))


@FUZZ
@given(edits=mu.EDITS, kind=st.sampled_from(["bin", "bin_ac31", "bin_text"]))
def test_dataflash(cli_worker, seeds, scratch, edits, kind) -> None:
    TRIED["dataflash"] += 1
    f = _fresh(scratch) / ("m.log" if kind == "bin_text" else "m.bin")
    f.write_bytes(mu.apply_edits(seeds[kind].read_bytes(), edits))
    check_call(cli_worker.run("logs", f))
    check_call(cli_worker.run("latency", seeds["bin_leader"], f, "--bootstrap", "20"))


@FUZZ
@given(
    edits=mu.EDITS,
    line_op=st.sampled_from(["bytes", "junk", "tear", "replace", "deep", "huge"]),
    which=st.integers(0, 10**6),
    val=st.sampled_from(range(len(mu.INTERESTING))),
)
def test_events(cli_worker, seeds, scratch, edits, line_op, which, val) -> None:
    TRIED["events.jsonl"] += 1
    run = _fresh(scratch) / "fly"
    shutil.copytree(seeds["run"], run)
    raw = (run / "events.jsonl").read_bytes()
    lines = raw.split(b"\n")
    i = which % max(1, len(lines) - 1)
    if line_op == "bytes":
        raw = mu.apply_edits(raw, edits)
    elif line_op == "junk":
        lines.insert(i, edits[0][2])
        raw = b"\n".join(lines)
    elif line_op == "tear":
        raw = raw.rstrip(b"\n")
        raw = raw[: len(raw) - 1 - which % 40]
    elif line_op == "deep":
        lines.insert(i, mu.deep_json(10_000 + which % 90_000).encode())
        raw = b"\n".join(lines)
    elif line_op == "huge":
        lines.insert(i, b'{"t_unix_s": 1e308, "kind": "leader_target", "sysid": 1e308, "north_m": 1e308}')
        raw = b"\n".join(lines)
    else:
        try:
            ev = json.loads(lines[i])
            ev = mu.apply_tree_edits({"e": ev}, [("replace", which, val)])["e"]
            lines[i] = json.dumps(ev, allow_nan=True).encode()
        except ValueError:
            pass
        raw = b"\n".join(lines)
    (run / "events.jsonl").write_bytes(raw)
    check_call(cli_worker.run("latency", run, "--bootstrap", "20"))


# --- policies, checkpoints, configs --------------------------------------------------------------


@FUZZ
@given(tree=mu.TREE_EDITS, edits=mu.EDITS, raw_bytes=st.booleans())
def test_policy_json(cli_worker, seeds, scratch, tree, edits, raw_bytes) -> None:
    TRIED["policy.json"] += 1
    pol = _fresh(scratch) / "policy"
    shutil.copytree(seeds["policy"], pol)
    text = (pol / "policy.json").read_bytes()
    if raw_bytes:
        out = mu.apply_edits(text, edits)
    else:
        out = json.dumps(mu.apply_tree_edits(json.loads(text), tree), allow_nan=True).encode()
    (pol / "policy.json").write_bytes(out)
    check_call(cli_worker.run("eval", pol, "--episodes", "1"))


@FUZZ
@given(tree=mu.TREE_EDITS, delta=st.sampled_from([0, 0, 0, 1, -1, 10**6]), edits=mu.EDITS, data=st.booleans())
def test_policy_safetensors(cli_worker, seeds, scratch, tree, delta, edits, data) -> None:
    TRIED["policy.safetensors"] += 1
    pol = _fresh(scratch) / "policy"
    shutil.copytree(seeds["policy"], pol)
    header, body = mu.split_safetensors((pol / "policy.safetensors").read_bytes())
    if data:
        body = mu.apply_edits(body, edits)
    (pol / "policy.safetensors").write_bytes(
        mu.join_safetensors(mu.apply_tree_edits(header, tree), body, length_delta=delta)
    )
    check_call(cli_worker.run("eval", pol, "--episodes", "1"))


@FUZZ
@given(tree=mu.TREE_EDITS, edits=mu.EDITS, mode=st.sampled_from(["header", "bytes"]))
def test_checkpoint(cli_worker, seeds, scratch, tree, edits, mode) -> None:
    TRIED["checkpoint"] += 1
    run = _fresh(scratch) / "train"
    shutil.copytree(seeds["train"], run)
    ck = run / "checkpoint.safetensors"
    raw = ck.read_bytes()
    if mode == "bytes":
        ck.write_bytes(mu.apply_edits(raw, edits))
    else:
        header, body = mu.split_safetensors(raw)
        ck.write_bytes(mu.join_safetensors(mu.apply_tree_edits(header, tree), body))
    check_call(cli_worker.run("train", "--resume", run, "--episodes", "4"))


@FUZZ
@given(tree=mu.TREE_EDITS, edits=mu.EDITS, mode=st.sampled_from(["tree", "tree", "bytes", "deep"]))
def test_toml(cli_worker, seeds, scratch, tree, edits, mode) -> None:
    TRIED["toml"] += 1
    f = _fresh(scratch) / "c.toml"
    base = {**TINY_TOML, "ppo": {"gamma": 0.9, "lr": 1e-3}, "train": {"episodes": 2}}
    if mode == "bytes":
        f.write_bytes(mu.apply_edits(mu.to_toml(base).encode(), edits))
    elif mode == "deep":
        f.write_text(mu.to_toml(TINY_TOML) + "x = " + mu.deep_json(5000) + "\n")
    else:
        f.write_text(mu.to_toml(mu.apply_tree_edits(base, tree)))
    check_call(cli_worker.run("eval", "--baseline", "random", "-c", f, "--episodes", "1"))


# --- worlds and geodata --------------------------------------------------------------------------


@FUZZ
@given(
    edits=mu.EDITS,
    mode=st.sampled_from(["bytes", "member", "member"]),
    key=st.sampled_from(["occupied", "voxel_m", "origin_lla"]),
    val=st.sampled_from(range(len(mu.NPZ_VALUES))),
)
def test_world_npz(cli_worker, seeds, scratch, edits, mode, key, val) -> None:
    TRIED["world.npz"] += 1
    f = _fresh(scratch) / "w.npz"
    if mode == "bytes":
        f.write_bytes(mu.apply_edits(seeds["world"].read_bytes(), edits))
    else:
        with np.load(seeds["world"]) as z:
            members = {k: z[k] for k in z.files}
        members[key] = mu.NPZ_VALUES[val]
        f.write_bytes(mu.npz_bytes(members))
    check_call(cli_worker.run("world", "info", f))
    check_call(
        cli_worker.run("eval", "--baseline", "greedy", "--world", f, "-c", seeds["toml"], "--episodes", "1")
    )


@FUZZ
@given(tree=mu.TREE_EDITS, edits=mu.EDITS, raw_bytes=st.booleans())
def test_geojson(cli_worker, seeds, scratch, tree, edits, raw_bytes) -> None:
    pytest.importorskip("geopandas")
    TRIED["geojson"] += 1
    d = _fresh(scratch)
    f = d / "b.geojson"
    if raw_bytes:
        f.write_bytes(mu.apply_edits(seeds["geojson"].read_bytes(), edits))
    else:
        f.write_text(json.dumps(mu.apply_tree_edits(GEOJSON, tree), allow_nan=True))
    check_call(
        cli_worker.run(
            "world",
            "import",
            "--buildings",
            f,
            "--center",
            CENTER,
            "--size-m",
            "100,100",
            "--voxel-m",
            "5",
            "--ground-alt-m",
            "400",
            "-o",
            d / "site.npz",
        )  # fmt: skip
    )


CSV_CELLS = ["", "nan", "inf", "-inf", "1e308", "-1e308", "-1", "0", "91", "-181", "1e9", "x", '"a,b"', "1,2"]


@FUZZ
@given(
    edits=mu.EDITS,
    mode=st.sampled_from(["cell", "cell", "bytes", "header"]),
    which=st.integers(0, 10**6),
    cell=st.sampled_from(CSV_CELLS),
)
def test_beams_csv(cli_worker, seeds, scratch, edits, mode, which, cell) -> None:
    if "beams" not in seeds:
        pytest.skip("no examples/gas/beams.csv to start from")
    TRIED["beams.csv"] += 1
    f = _fresh(scratch) / "beams.csv"
    raw = seeds["beams"].read_text()
    lines = raw.splitlines()
    if mode == "bytes":
        f.write_bytes(mu.apply_edits(raw.encode(), edits))
    else:
        row = 0 if mode == "header" else 1 + which % (len(lines) - 1)
        cells = lines[row].split(",")
        cells[which % len(cells)] = cell if mode == "cell" else cell + "_col"
        lines[row] = ",".join(cells)
        f.write_text("\n".join(lines) + "\n")
    world = ROOT / "examples" / "world.npz"
    check_call(
        cli_worker.run("gas", "flux", f, "--world", world, "--wind-speed-mps", "4", "--wind-from-deg", "270")
    )


@FUZZ
@given(
    edits=mu.EDITS,
    mode=st.sampled_from(["cell", "cell", "bytes", "header"]),
    which=st.integers(0, 10**6),
    cell=st.sampled_from(CSV_CELLS),
)
def test_wind_csv(cli_worker, seeds, scratch, edits, mode, which, cell) -> None:
    if "wind" not in seeds or "beams" not in seeds:
        pytest.skip("no examples/gas/wind.csv and beams.csv to start from")
    TRIED["wind.csv"] += 1
    f = _fresh(scratch) / "wind.csv"
    raw = seeds["wind"].read_text()
    lines = raw.splitlines()
    if mode == "bytes":
        f.write_bytes(mu.apply_edits(raw.encode(), edits))
    else:
        row = 0 if mode == "header" else 1 + which % (len(lines) - 1)
        cells = lines[row].split(",")
        cells[which % len(cells)] = cell if mode == "cell" else cell + "_col"
        lines[row] = ",".join(cells)
        f.write_text("\n".join(lines) + "\n")
    world = ROOT / "examples" / "world.npz"
    check_call(cli_worker.run("gas", "flux", seeds["beams"], "--world", world, "--wind-file", f))

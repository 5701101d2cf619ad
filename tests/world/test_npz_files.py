"""World (and coverage) .npz files from strangers: no pickles, no zip bombs, one clear line each."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.errors import WorldError
from lfscan_cli.world.grid import World, load_world, save_world
from lfscan_cli.world.npz import read_npz


def _npz(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for k, v in members.items():
            z.writestr(k + ".npy", v)
    return path


def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=True)
    return b.getvalue()


def _good_members() -> dict[str, bytes]:
    return {"voxel_m": _npy(np.float64(4.0)), "origin_lla": _npy(np.array([47.0, 8.0, 400.0]))}


def test_a_zip_bomb_of_zeros_is_refused_before_it_is_unpacked(tmp_path: Path) -> None:
    # A bomb: 16 MiB of zeros in ~16 KB, whose header declares a 4 GiB array; then the same archive with
    # its directory claiming 3.75 GiB unpacked. Neither is unpacked, nothing large is allocated.
    header = io.BytesIO()
    shape = (2048, 2048, 1024)
    np.lib.format.write_array_header_1_0(header, {"descr": "|b1", "fortran_order": False, "shape": shape})
    p = _npz(tmp_path / "bomb.npz", {"occupied": header.getvalue() + bytes(1 << 24), **_good_members()})
    assert p.stat().st_size < 100_000
    with pytest.raises(WorldError, match="declares .*4,294,967,296 bytes"):
        load_world(p)
    raw = bytearray(p.read_bytes())
    cd = raw.index(b"PK\x01\x02")  # central directory entry of occupied.npy: uncompressed size at +24
    raw[cd + 24 : cd + 28] = (0xF0000000).to_bytes(4, "little")
    p.write_bytes(bytes(raw))
    with pytest.raises(WorldError, match="unpacks to 4,026,531,840 bytes"):
        load_world(p)


def test_a_huge_declared_shape_is_refused(tmp_path: Path) -> None:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "|b1", "fortran_order": False, "shape": (10**6, 10**6, 10**6)}
    )
    p = _npz(tmp_path / "huge.npz", {"occupied": header.getvalue() + b"\0" * 100, **_good_members()})
    with pytest.raises(WorldError, match="declares"):
        load_world(p)


@pytest.mark.parametrize(
    "header",
    [
        b"\x93NUMPY\x01\x00\x20\x00{'descr': '|b1', 'fortran_order': False, 'shape': (2, 2, 2\n",  # TokenError
        b"\x93NUMPY\x01\x00\x10\x00{'descr': ]]]]]]\n",
        b"\x93NUMPY\x09\x00\x10\x00{}              \n",
        b"not a npy at all",
    ],
)
def test_a_damaged_npy_header_is_one_line(tmp_path: Path, header: bytes) -> None:
    p = _npz(tmp_path / "bad.npz", {"occupied": header, **_good_members()})
    with pytest.raises(WorldError, match="damaged .npy header"):
        load_world(p)


def test_pickled_members_are_never_loaded(tmp_path: Path) -> None:
    obj = np.array([{"rm": "-rf"}], dtype=object)
    p = _npz(tmp_path / "pickle.npz", {"occupied": _npy(obj), **_good_members()})
    with pytest.raises(WorldError, match="pickle"):
        load_world(p)


def test_absurd_voxel_sizes_and_altitudes_are_refused(tmp_path: Path) -> None:
    occ = np.zeros((4, 4, 4), bool)
    for voxel_m, alt, msg in ((1e308, 400.0, "voxel_m"), (0.0, 400.0, "voxel_m"), (4.0, 1e300, "altitude")):
        p = _npz(
            tmp_path / "w.npz",
            {
                "occupied": _npy(occ),
                "voxel_m": _npy(np.float64(voxel_m)),
                "origin_lla": _npy(np.array([47, 8, alt])),
            },
        )
        with pytest.raises(WorldError, match=msg):
            load_world(p)


def test_truncated_member_and_png_say_what_they_are(tmp_path: Path) -> None:
    full = _npy(np.zeros((8, 8, 8), bool))
    p = _npz(tmp_path / "t.npz", {"occupied": full[:-100], **_good_members()})
    with pytest.raises(WorldError, match="truncated"):
        load_world(p)
    png = tmp_path / "x.npz"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(WorldError, match="it is a PNG image"):
        load_world(png)


def test_a_saved_world_still_round_trips_writable(tmp_path: Path) -> None:
    w = World(np.random.default_rng(0).random((5, 6, 7)) < 0.3, 2.5, (47.0, 8.0, 400.0))
    back = load_world(save_world(w, tmp_path / "w.npz"))
    assert np.array_equal(back.occupied, w.occupied) and back.occupied.flags.writeable
    f = np.asfortranarray(w.occupied)
    p = _npz(tmp_path / "f.npz", {"occupied": _npy(f), **_good_members()})
    assert np.array_equal(read_npz(p, max_bytes=1000, error=WorldError)["occupied"], w.occupied)


def test_plots_of_a_png_say_what_the_file_is_not(run_cli, tmp_path: Path) -> None:
    png = tmp_path / "x.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    for fig, what in (
        ("training", "not a metrics.csv"),
        ("trajectory", "not a readable .npz"),
        ("coverage", "not a readable .npz"),
    ):
        r = run_cli("plot", fig, png, "-o", tmp_path / f"{fig}.png")
        assert r.code == 1 and what in r.err and "PNG image" in r.err and "pickle" not in r.err, r.err
        assert len(r.err.strip().splitlines()) == 1

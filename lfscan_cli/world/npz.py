"""Reading .npz files someone handed us: no pickles, sizes checked before anything is allocated.

`np.load` trusts the archive: a 2 MB zip of zeros declares a 4 GB array and gets it, a damaged .npy
header raises tokenizer errors, a PNG is reported as "pickled data" with advice to load it unsafely.
`read_npz` opens the zip itself, reads each wanted member's .npy header, refuses object dtypes and
arrays larger than the caller's cap (by the header's own shape, before reading), then reads exactly
the bytes the header promises. Every failure is the caller's error class with one sentence.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lfscan_cli.errors import LfscanError

# What a file is when it is not a .npz: the first bytes of formats users hand us by mistake.
_MAGIC: tuple[tuple[bytes, str], ...] = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"%PDF", "a PDF document"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"<?xml", "an XML/SVG file"),
    (b"<svg", "an SVG image"),
    (b"\x1f\x8b", "a gzip file"),
    (b"\x93NUMPY", "a single .npy array (np.save), not a .npz archive"),
    (b"\xa3\x95", "a DataFlash log"),
    (b"SQLite format 3", "an SQLite database"),
    (b"\x80", "a Python pickle"),
)


def describe_file(head: bytes) -> str:
    """A guess at what a file is from its first bytes ('a PNG image', 'text', 'empty')."""
    if not head:
        return "empty"
    for magic, what in _MAGIC:
        if head.startswith(magic):
            return what
    if len(head) > 8 and head[8] in (0xFD, 0xFE) and head[0] < 0x20:
        return "possibly a MAVLink tlog"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return "binary data of an unknown format"
    s = text.lstrip()
    if s.startswith(("{", "[")):
        return "JSON text"
    return "text"


def read_npz(
    path: str | Path,
    names: Iterable[str] | None = None,
    *,
    max_bytes: int,
    error: type[LfscanError],
    what: str = "file",
) -> dict[str, np.ndarray]:
    """The arrays of a .npz (only `names` when given; missing names are simply absent).

    Each array may hold at most `max_bytes` (by its header, checked before reading), the whole file
    4x that. Raises `error` ("{what} PATH ...") for a missing file, a file that is not a .npz (saying
    what it looks like), a damaged member, an object (pickle) dtype, or an array over the cap.
    """
    p = Path(path)
    if not p.exists():
        raise error(f"{what} not found: {p}")
    if p.is_dir():
        raise error(f"{what} {p} is a folder, not a .npz file")
    try:
        with open(p, "rb") as f:
            head = f.read(64)
    except OSError as e:
        raise error(f"cannot read {what} {p}: {e.strerror or e}") from None
    if not head.startswith(b"PK\x03\x04") and not head.startswith(b"PK\x05\x06"):
        raise error(f"{what} {p} is not a readable .npz (not a zip archive: it is {describe_file(head)})")
    want = None if names is None else set(names)
    out: dict[str, np.ndarray] = {}
    total = 0
    try:
        with zipfile.ZipFile(p) as z:
            for info in z.infolist():
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if want is not None and key not in want:
                    continue
                if info.file_size > max_bytes + 4096:
                    raise error(
                        f"{what} {p}: {key} unpacks to {info.file_size:,} bytes, more than the "
                        f"{max_bytes:,} allowed"
                    )
                total += info.file_size
                if total > 4 * max_bytes:
                    raise error(f"{what} {p} unpacks to more than {4 * max_bytes:,} bytes")
                with z.open(info) as m:
                    out[key] = _read_member(m, key, max_bytes, error, f"{what} {p}")
    except LfscanError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, NotImplementedError) as e:
        raise error(f"{what} {p} is not a readable .npz (damaged: {_one_line(e)})") from None
    except (ValueError, RuntimeError) as e:  # zlib errors, encrypted members
        raise error(f"{what} {p} is not a readable .npz (damaged: {_one_line(e)})") from None
    except MemoryError:
        raise error(f"{what} {p} is too large to load into memory") from None
    return out


def _read_member(m, key: str, max_bytes: int, error: type[LfscanError], where: str) -> np.ndarray:
    from numpy.lib import format as npf

    try:
        version = npf.read_magic(m)
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(m, max_header_size=10_000)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npf.read_array_header_2_0(m, max_header_size=10_000)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except LfscanError:
        raise
    except Exception as e:  # noqa: BLE001 - numpy's header parser raises tokenizer, syntax, value errors
        raise error(f"{where}: {key} has a damaged .npy header ({type(e).__name__})") from None
    if dtype.hasobject:
        raise error(f"{where}: {key} holds Python objects (a pickle); lfscan never loads those")
    if not all(isinstance(d, int) and d >= 0 for d in shape):
        raise error(f"{where}: {key} has an invalid shape {shape}")
    count = 1
    for d in shape:
        count *= d
    nbytes = count * dtype.itemsize
    if nbytes > max_bytes:
        raise error(f"{where}: {key} declares {shape} of {dtype} ({nbytes:,} bytes), more than {max_bytes:,}")
    data = bytearray(nbytes)  # writable, and allocated only after the size check
    view, got = memoryview(data), 0
    while got < nbytes:
        k = m.readinto(view[got:])
        if not k:
            raise error(f"{where}: {key} is truncated ({got:,} of {nbytes:,} bytes)")
        got += k
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__

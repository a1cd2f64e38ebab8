"""Helpers of the fault matrix (tests/test_faults*.py): drive copies to damage, CLI runs, the clean-error check."""

from __future__ import annotations

import shutil
from pathlib import Path

from click.testing import CliRunner


def copy_drive(src: Path, dst_root: Path) -> Path:
    """A copy of a drive (and its date folder's calibration) that a test may damage."""
    date = dst_root / src.parent.name
    date.mkdir(parents=True)
    for f in src.parent.glob("calib_*.txt"):
        shutil.copy(f, date / f.name)
    return Path(shutil.copytree(src, date / src.name))


def run(main, *args):
    """Invoke a click command in-process with string arguments."""
    return CliRunner().invoke(main, [str(a) for a in args])


def clean_error(res, *needles: str) -> None:
    """Exit 1 with a message holding every needle and no traceback."""
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and res.exception is None or isinstance(res.exception, SystemExit)
    for n in needles:
        assert n in res.output, (n, res.output)


def no_traceback(res) -> None:
    """Whatever the exit code: no traceback and no escaped exception."""
    assert "Traceback" not in res.output, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)


def tiny_train_args(train, val, out, config: str = "paper-rgb-s") -> list:
    """`roadseg train` arguments for one quick epoch of a tiny model (HRNet-W18-Small-v2 at 32x64, no workers)."""
    return ["train", "--train", train, "--val", val, "--config", config, "--backbone", "hrnet_w18_small_v2"] + [
        "--height",
        "32",
        "--width",
        "64",
        "--epochs",
        "1",
        "--workers",
        "0",
        "--quiet",
        "--out",
        out,
    ]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file under ``root``: compare two to see what a run wrote."""
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in Path(root).rglob("*") if p.is_file()}


def written_outside(root: Path, out: Path, before: dict[str, tuple[int, int]]) -> list[str]:
    """Files under ``root`` but not under ``out`` created or changed since ``before`` (snapshot)."""
    out = Path(out).resolve()
    after = snapshot(root)
    return sorted(p for p, st in after.items() if before.get(p) != st and not Path(p).resolve().is_relative_to(out))


def png_bytes(width: int, height: int, colour_type: int = 2, rows=None) -> bytes:
    """A PNG (8-bit, ``colour_type`` 0 grey or 2 RGB) of ``width`` x ``height``: IDAT of the zero-filled ``rows``
    given (None: one empty deflate stream, a tiny file whose header alone declares the size)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    if rows is None:
        idat = zlib.compress(b"")
    else:
        z = zlib.compressobj(9)
        row = bytes(1 + width * (3 if colour_type == 2 else 1))
        idat = b"".join(z.compress(row) for _ in range(rows)) + z.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")

"""Write the regression corpus of hostile uploads to ``tests/regression_inputs/`` (deterministic bytes).

Every file is an input that broke (or would break) the readers before header validation and the parse
sandbox: huge VLR/EVLR/point/chunk counts, offsets past the end, a LAZ whose chunk table lands in
garbage (the "first half + whole file" abort), PLY/PCD counts far beyond their bodies, an LZF size
word of 4 GB. ``tests/test_untrusted.py`` reads each one and expects InvalidPointCloud, never a crash,
and checks that this script still writes the same bytes. Inputs found by ``bench/fuzz_uploads.py``
(``--save-failures DIR``) are added here as ``fuzz_*.bin`` files, kept as committed bytes.

Usage: ``python tools/make_regression_corpus.py [--out DIR]``
"""

from __future__ import annotations

import argparse
import datetime as dt
import struct
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from indexer.io import write_las, write_pcd  # noqa: E402

OUT = REPO / "tests" / "regression_inputs"
DATE = dt.date(2024, 1, 1)


def _points(n: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 50, n), rng.uniform(0, 50, n), rng.uniform(0, 10, n)]) + [500_000, 4_000_000, 0]


def _written(writer: Callable[[Path], None], suffix: str) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"seed{suffix}"
        writer(path)
        return path.read_bytes()


def las_seed(point_format: int = 3, compressed: bool = False) -> bytes:
    """A small LAS/LAZ (60 points, EPSG:32611) written by our own writer."""
    suffix = ".laz" if compressed else ".las"
    return _written(
        lambda p: write_las(p, _points(), crs=32611, classification=np.full(60, 2, np.uint8),
                            point_format=point_format, creation_date=DATE),
        suffix,
    )


def _patch(data: bytes, offset: int, fmt: str, *values: int) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, *values)
    return bytes(out)


def _chunk_table_offset(laz: bytes) -> int:
    (data_offset,) = struct.unpack_from("<I", laz, 96)
    return data_offset


def las_cases() -> dict[str, bytes]:
    """LAS/LAZ header fields set to extreme values."""
    las, laz, laz14 = las_seed(), las_seed(compressed=True), las_seed(6, compressed=True)
    table_at = struct.unpack_from("<q", laz, _chunk_table_offset(laz))[0]
    return {
        "las_magic_then_0x07.laz": b"LASF" + b"\x07" * 500,  # issue 13, reproduction 1
        "las_vlr_count_huge.las": _patch(las, 100, "<I", 0x07070707),
        "las_point_count_huge.las": _patch(las, 107, "<I", 0xFFFFFFFF),
        "las_record_length_zero.las": _patch(las, 105, "<H", 0),
        "las_point_format_99.las": _patch(las, 104, "<B", 99),
        "las_data_offset_past_end.las": _patch(las, 96, "<I", 0x7FFFFFFF),
        "las_header_size_huge.las": _patch(las, 94, "<H", 0xFFFF),
        "las_version_9_9.las": _patch(las, 24, "<BB", 9, 9),
        "las_header_only.las": las[:227],
        "laz_half_then_whole.laz": laz[: len(laz) // 2] + laz,  # issue 13, reproduction 2 (small seed)
        "laz_chunk_table_past_end.laz": _patch(laz, _chunk_table_offset(laz), "<q", 1 << 40),
        "laz_chunk_table_before_data.laz": _patch(laz, _chunk_table_offset(laz), "<q", 8),
        "laz_chunk_count_huge.laz": _patch(laz, table_at + 4, "<I", 0xFFFFFFF0),
        "laz_point_count_huge.laz": _patch(laz, 107, "<I", 0xFFFFFFFF),
        "laz14_point_count_2_60.laz": _patch(laz14, 247, "<Q", 1 << 60),
        "laz14_evlr_count_huge.laz": _patch(laz14, 235, "<QI", 375, 0xFFFFFFFF),
        "laz14_evlr_start_past_end.laz": _patch(laz14, 235, "<QI", 1 << 62, 1),
        "laz_truncated_in_points.laz": laz[: len(laz) * 2 // 3],
        # fuzz finds: lazrs zero-fills every LAZ 1.4 layer size it reads (flipped size word → 1.3 GB, 1 s)
        "laz14_layer_size_huge.laz": _patch(laz14, _chunk_table_offset(laz14) + 8 + 30 + 4, "<I", 0xFFFFFFF0),
        # ... and decoding past the last chunk reads the chunk table as layer sizes (a 3.7 GB abort)
        "laz14_point_count_past_chunks.laz": _patch(laz14, 247, "<Q", 61),
    }


def _ply_head(fmt: str, count: int, props: str = "property float x\nproperty float y\nproperty float z\n") -> bytes:
    return f"ply\nformat {fmt} 1.0\nelement vertex {count}\n{props}end_header\n".encode()


def ply_pcd_cases() -> dict[str, bytes]:
    """PLY and PCD element counts × sizes far beyond the bytes present; broken compressed sizes."""
    xyz = _points(40) - [500_000, 4_000_000, 0]
    body = xyz.astype("<f4").tobytes()
    pcd_bin = _written(lambda p: write_pcd(p, xyz, binary=True), ".pcd")
    head_end = pcd_bin.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = pcd_bin[:head_end].decode()
    comp_head = header.replace("DATA binary", "DATA binary_compressed").encode()
    lists = "property list uint uint8 face\n"
    return {
        "ply_vertex_count_4e9.ply": _ply_head("binary_little_endian", 4_000_000_000) + body,
        "ply_ascii_count_huge.ply": _ply_head("ascii", 10**12) + b"1 2 3\n" * 10,
        "ply_list_count_huge.ply": _ply_head("binary_little_endian", 2, "property float x\nproperty float y\n"
                                             "property float z\n" + lists) + body[:24] + b"\xff\xff\xff\xff" + b"\x00" * 8,
        "ply_negative_count.ply": _ply_head("binary_little_endian", -5) + body,
        "ply_no_end_header.ply": b"ply\nformat ascii 1.0\n" + b"comment " + b"x" * 65_600 + b"\n",
        "ply_text_garbage.ply": _ply_head("ascii", 3) + b"1 2 x\n\xff\xfe 3 4\n",
        "pcd_points_huge.pcd": pcd_bin.replace(b"POINTS 40", b"POINTS 4000000000").replace(b"WIDTH 40", b"WIDTH 4000000000"),
        "pcd_count_huge.pcd": pcd_bin.replace(b"COUNT 1 1 1", b"COUNT 1 1 1000000000"),
        "pcd_size_3.pcd": pcd_bin.replace(b"SIZE 4 4 4", b"SIZE 4 4 3"),
        "pcd_fields_size_mismatch.pcd": pcd_bin.replace(b"SIZE 4 4 4", b"SIZE 4 4"),
        "pcd_compressed_4gb.pcd": comp_head + struct.pack("<II", 32, 0xFFFFFFFF) + b"\x00" * 32,
        "pcd_compressed_size_past_end.pcd": comp_head + struct.pack("<II", 0x7FFFFFFF, 480) + b"\x00" * 32,
        "pcd_points_not_int.pcd": pcd_bin.replace(b"POINTS 40", b"POINTS 4e9"),
        "pcd_ascii_count_huge.pcd": b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                    b"WIDTH 100000000\nHEIGHT 1\nPOINTS 100000000\nDATA ascii\n1 2 3\n",
        # fuzz find: no DATA line among the 10 header lines pypcd4 reads, and a huge COUNT (20 s, 1 GB)
        "pcd_no_data_line_count_huge.pcd": b"VERSION 0.7\nSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                           b"COUNT 1 1 765670204\nWIDTH 40\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
                                           b"POINTS 40\nDATA binary\n" + body,
        "not_a_point_cloud.bin": b"\x00GIF89a" + bytes(range(256)) * 2,
    }


def corpus() -> dict[str, bytes]:
    """Every generated corpus file by name."""
    return {**las_cases(), **ply_pcd_cases()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, data in corpus().items():
        (args.out / name).write_bytes(data)
    print(f"wrote {len(corpus())} files to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Point-cloud ingest (PLY, PCD, LAS, LAZ, COPC) and writers, shared by the indexer and the service.

Result type
    :class:`PointCloud` — ``xyz`` (N, 3) float64 in the units of the source's CRS as stored in the
    file (no reprojection here; :func:`indexer.crs.to_utm` converts to UTM metres, heights included);
    ``intensity`` (N,) float32 or None; ``classification`` (N,) uint8 (ASPRS classes) or None;
    ``gps_time`` (N,) float64 seconds or None; ``crs`` a :class:`pyproj.CRS` or None; ``meta`` a dict
    (``format``, ``source``, ``header_point_count``, ``points_read`` (decoded), ``points_dropped``
    (by class), ``points_returned``, ``creation_date`` (:class:`datetime.date` or None),
    ``gps_time_type`` ("adjusted_standard", "week" or None), ``crs_source`` ("explicit", "file" or
    None), ``file_crs`` (the file's own CRS or None), ``bounds_query``, and format-specific entries:
    LAS ``las_version``/``point_format``/``scales``/``offsets``, PLY ``ply_text``/``ply_byte_order``,
    PCD ``pcd_encoding``/``pcd_fields``). ``meta`` holds Python objects (a CRS, a date): not JSON.

Input
    A path or raw bytes (an HTTP upload). The format is sniffed from the magic bytes (``ply`` line,
    ``# .PCD``/``VERSION`` header, ``LASF``; COPC is a LAZ whose first VLR is the COPC info VLR);
    ``fmt=`` ("ply", "pcd", "las", "laz", "copc") overrides the sniffing.

Errors
    Every problem with the input raises :class:`model.errors.InvalidPointCloud` (or a subclass:
    :class:`~model.errors.UnsupportedFormat` for unknown formats) with a message that names the source
    and says what is wrong: empty input, truncated or corrupt data (the header promises more points
    than the file holds), missing x/y/z fields, non-finite coordinates. Decoder failures of any kind
    are converted, including lazrs panics (``pyo3_runtime.PanicException``, a ``BaseException``);
    only ``KeyboardInterrupt``, ``SystemExit``, ``GeneratorExit`` and ``MemoryError`` pass through.
    NaN/inf coordinates: the file is refused (never silently dropped) since they mean a broken export;
    note that organized ROS clouds that mark missing returns with NaN must be made dense first.

Header validation (untrusted input)
    Before any decoder runs, the header's counts and offsets are checked against the bytes present
    (microseconds, no allocation in proportion to a claimed count): LAS version, header size, point
    data offset, point format and record length, point count × record length (LAS), every VLR and
    EVLR inside the file, the LAZ chunk table's offset, version and count (at most one chunk per point
    and per record length of chunk data), the point count against what the chunk table holds, and
    each LAZ 1.4 chunk's layer sizes against its bytes; PLY element counts × row sizes and a complete
    header in the first 64 KiB; PCD FIELDS/SIZE/TYPE/COUNT consistency, POINTS × row size (binary),
    values × 2 bytes (ASCII) and the binary_compressed size words (LZF expands at most 90×). What
    still gets through is contained by :mod:`indexer.sandbox` (the service decodes uploads there).

Drop-class policy
    ASPRS noise classes ``model.contract.NOISE_CLASSES`` (7 low noise, 18 high noise) are dropped at
    read time by default; ``drop_classes`` replaces that set (pass ``(*NOISE_CLASSES, 12)`` to drop
    more, ``()`` to keep everything). The number dropped is ``meta["points_dropped"]``. An empty
    result after dropping/bounds is returned as is (the caller decides; preprocessing raises
    ``TooSparse``); a file holding no points is refused.

CRS policy
    ``crs=`` given → it overrides whatever the file says (``meta["crs_source"] == "explicit"``);
    otherwise the file's CRS (WKT VLR preferred, else GeoTIFF keys: laspy ``header.parse_crs()``);
    PLY/PCD carry none. Refusing files without a CRS, feet → metres and the vertical unit (that of a
    compound CRS's vertical part, else the horizontal unit) are handled in :mod:`indexer.crs`.

Chunked reading
    LAS/LAZ are streamed with ``laspy.open(...).chunk_iterator(chunk_size)`` (lazrs backend), noise
    classes dropped per chunk; :func:`iter_las_chunks` exposes the chunks for tiling huge files.
    COPC with ``bounds`` uses ``laspy.CopcReader`` and a ``laspy.copc.Bounds`` query (only the octree
    nodes that overlap are decompressed); other formats are filtered after reading.
"""

from __future__ import annotations

import datetime as _dt
import io
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import laspy
import numpy as np
import plyfile
import pypcd4
import pyproj
from laspy.copc import Bounds as _CopcBounds

from model.contract import NOISE_CLASSES
from model.errors import InvalidPointCloud, UnsupportedFormat

__all__ = [
    "FORMATS",
    "LasInfo",
    "PointCloud",
    "gps_to_utc",
    "iter_las_chunks",
    "las_gps_date",
    "las_info",
    "read_point_cloud",
    "sniff_format",
    "write_las",
    "write_pcd",
    "write_ply",
]

FORMATS: tuple[str, ...] = ("ply", "pcd", "las", "laz", "copc")
"""Format names accepted by ``fmt=`` and returned by :func:`sniff_format`."""

Source = str | os.PathLike | bytes | bytearray | memoryview
BoundsXY = tuple[float, float, float, float]

_PASS_THROUGH = (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError)
_INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance", "remission", "i")
_LAZ = laspy.LazBackend.Lazrs


@dataclass
class PointCloud:
    """A point cloud as read from a file.

    ``xyz`` (N, 3) float64 in the source CRS units; ``intensity`` (N,) float32 | None;
    ``classification`` (N,) uint8 | None; ``gps_time`` (N,) float64 s | None; ``crs`` pyproj.CRS | None.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    classification: np.ndarray | None = None
    gps_time: np.ndarray | None = None
    crs: pyproj.CRS | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class LasInfo:
    """Header summary of a LAS/LAZ/COPC file; ``bounds`` (xmin, ymin, zmin, xmax, ymax, zmax) in file units."""

    path: Path
    point_count: int
    bounds: tuple[float, float, float, float, float, float]
    crs: pyproj.CRS | None
    creation_date: _dt.date | None
    gps_time_type: str | None
    size_bytes: int
    format: str = "las"
    version: str = ""
    point_format: int = -1


# ----------------------------------------------------------------------------------------------------
# helpers


def _source_name(source: Source, name: str | None) -> str:
    if name:
        return str(name)
    if isinstance(source, (bytes, bytearray, memoryview)):
        return "<upload>"
    return str(source)


@contextmanager
def _converting(src: str, what: str) -> Iterator[None]:
    """Turn any decoder failure (including lazrs panics, a BaseException) into InvalidPointCloud."""
    try:
        yield
    except InvalidPointCloud:
        raise
    except _PASS_THROUGH:
        raise
    except BaseException as exc:  # noqa: BLE001 - pyo3 PanicException is a BaseException
        raise _as_invalid(exc, src, what) from exc


def _as_invalid(exc: BaseException, src: str, what: str) -> InvalidPointCloud:
    text = str(exc).strip()
    detail = text.splitlines()[0] if text else type(exc).__name__
    if len(detail) > 200:
        detail = detail[:200] + "..."
    return InvalidPointCloud(f"{src}: {what} ({type(exc).__name__}: {detail})")


def _load_bytes(source: Source, src: str) -> bytes | None:
    """Raw bytes for a bytes source; None for a path (checked to exist and be non-empty)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        if not data:
            raise InvalidPointCloud(f"{src}: empty upload (0 bytes)")
        return data
    path = Path(source)
    if not path.is_file():
        raise InvalidPointCloud(f"{src}: no such file")
    if path.stat().st_size == 0:
        raise InvalidPointCloud(f"{src}: empty file (0 bytes)")
    return None


def _head(source: Source, data: bytes | None, n: int = 4096) -> bytes:
    if data is not None:
        return data[:n]
    with open(source, "rb") as fh:  # type: ignore[arg-type]
        return fh.read(n)


def _open_binary(source: Source, data: bytes | None) -> BinaryIO:
    return io.BytesIO(data) if data is not None else open(source, "rb")  # type: ignore[arg-type]


def _is_pcd_header(head: bytes) -> bool:
    for raw in head.split(b"\n")[:12]:
        line = raw.strip()
        if not line:
            continue
        if line.startswith(b"# .PCD") or line.startswith(b"VERSION") or line.startswith(b"FIELDS"):
            return True
        if line.startswith(b"#"):
            continue
        return False
    return False


def _las_kind(head: bytes) -> str:
    """'las', 'laz' or 'copc' from the first bytes of a LASF file (public header + first VLR)."""
    if len(head) < 105:
        return "las"
    header_size = int.from_bytes(head[94:96], "little")
    compressed = bool(head[104] & 0xC0)
    if compressed and len(head) >= header_size + 54:
        vlr = head[header_size : header_size + 54]
        if vlr[2:18].rstrip(b"\0") == b"copc" and int.from_bytes(vlr[18:20], "little") == 1:
            return "copc"
    return "laz" if compressed else "las"


def sniff_format(head: bytes) -> str | None:
    """Format name ("ply", "pcd", "las", "laz", "copc") from the first bytes of a file, or None."""
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        return "ply"
    if head.startswith(b"LASF"):
        return _las_kind(head)
    if _is_pcd_header(head):
        return "pcd"
    return None


def _check_finite(xyz: np.ndarray, src: str) -> None:
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        raise InvalidPointCloud(
            f"{src}: {bad} of {len(xyz)} points have non-finite (NaN or inf) x/y/z coordinates; "
            "the file is refused (fix the export rather than drop points silently)"
        )


def _apply_bounds(mask: np.ndarray | None, xyz: np.ndarray, bounds: BoundsXY | None) -> np.ndarray | None:
    if bounds is None:
        return mask
    xmin, ymin, xmax, ymax = bounds
    inside = (xyz[:, 0] >= xmin) & (xyz[:, 0] <= xmax) & (xyz[:, 1] >= ymin) & (xyz[:, 1] <= ymax)
    return inside if mask is None else (mask & inside)


def _subset(pc: PointCloud, keep: np.ndarray) -> PointCloud:
    def cut(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[keep]

    return PointCloud(
        xyz=pc.xyz[keep],
        intensity=cut(pc.intensity),
        classification=cut(pc.classification),
        gps_time=cut(pc.gps_time),
        crs=pc.crs,
        meta=pc.meta,
    )


def _concat(parts: list[PointCloud], template: PointCloud | None = None) -> PointCloud:
    if not parts:
        assert template is not None
        return template

    def cat(name: str) -> np.ndarray | None:
        arrays = [getattr(p, name) for p in parts]
        if any(a is None for a in arrays):
            return None
        return np.concatenate(arrays)

    first = parts[0]
    return PointCloud(
        xyz=np.concatenate([p.xyz for p in parts]).reshape(-1, 3),
        intensity=cat("intensity"),
        classification=cat("classification"),
        gps_time=cat("gps_time"),
        crs=first.crs,
        meta=first.meta,
    )


def _drop_mask(classification: np.ndarray | None, drop: tuple[int, ...]) -> np.ndarray | None:
    if classification is None or not drop:
        return None
    return ~np.isin(classification, drop)


# ----------------------------------------------------------------------------------------------------
# LAS / LAZ / COPC


def _gps_time_type(header: laspy.LasHeader) -> str | None:
    try:
        kind = header.global_encoding.gps_time_type
    except AttributeError:
        return None
    return "adjusted_standard" if int(kind) == 1 else "week"


def _creation_date(header: laspy.LasHeader) -> _dt.date | None:
    try:
        date = header.creation_date
    except (ValueError, OverflowError):
        return None
    if date is None or date.year <= 1:
        return None
    return date


def _file_crs(header: laspy.LasHeader) -> tuple[pyproj.CRS | None, str | None]:
    try:
        return header.parse_crs(), None
    except _PASS_THROUGH:
        raise
    except BaseException as exc:  # noqa: BLE001 - a malformed CRS record must not crash the read
        return None, f"{type(exc).__name__}: {exc}"


def _las_meta(header: laspy.LasHeader, fmt: str, src: str) -> dict[str, Any]:
    return {
        "format": fmt,
        "source": src,
        "header_point_count": int(header.point_count),
        "creation_date": _creation_date(header),
        "gps_time_type": _gps_time_type(header),
        "las_version": str(header.version),
        "point_format": int(header.point_format.id),
        "scales": tuple(float(s) for s in header.scales),
        "offsets": tuple(float(o) for o in header.offsets),
    }


def _record_to_cloud(points: Any, has_gps: bool) -> PointCloud:
    xyz = np.empty((len(points), 3), dtype=np.float64)
    xyz[:, 0] = points.x
    xyz[:, 1] = points.y
    xyz[:, 2] = points.z
    return PointCloud(
        xyz=xyz,
        intensity=np.asarray(points.intensity, dtype=np.float32),
        classification=np.asarray(points.classification, dtype=np.uint8),
        gps_time=np.asarray(points.gps_time, dtype=np.float64) if has_gps else None,
    )


# ----------------------------------------------------------------------------------------------------
# header validation before any decoder allocates (LAS/LAZ/COPC): struct reads of the raw header


ReadAt = Callable[[int, int], bytes]
"""``read_at(offset, n)``: up to ``n`` bytes of the source from byte ``offset``."""

_LAS_MIN_RECORD = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}
_LAS_MIN_HEADER = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375}
_VLR_HEADER = 54
_EVLR_HEADER = 60
_LASZIP_USER = b"laszip encoded"
_LASZIP_RECORD = 22204
_LASZIP_VARIABLE_CHUNK = 0xFFFFFFFF


@dataclass
class _LasHead:
    """The raw LAS public-header fields the checks need (byte offsets and counts, as in the file)."""

    version: tuple[int, int]
    header_size: int
    data_offset: int
    n_vlrs: int
    point_format: int
    compressed: bool
    record_length: int
    point_count: int
    evlr_start: int = 0
    n_evlrs: int = 0


def _read_at(source: Source, data: bytes | None) -> ReadAt:
    if data is not None:
        return lambda off, n: data[off : off + n]

    def read(off: int, n: int) -> bytes:
        with open(source, "rb") as fh:  # type: ignore[arg-type]
            fh.seek(off)
            return fh.read(n)

    return read


def _parse_las_head(raw: bytes, size: int, src: str) -> _LasHead:
    if len(raw) < 227:
        raise InvalidPointCloud(f"{src}: truncated LAS header ({size} bytes; a LAS header needs at least 227)")
    major, minor = raw[24], raw[25]
    if major != 1 or minor not in _LAS_MIN_HEADER:
        raise InvalidPointCloud(f"{src}: unsupported LAS version {major}.{minor} (supported: 1.0 to 1.4)")
    header_size, data_offset, n_vlrs, fmt_byte, record_length, legacy = struct.unpack_from("<HIIBHI", raw, 94)
    head = _LasHead((major, minor), header_size, data_offset, n_vlrs, fmt_byte & 0x3F, bool(fmt_byte & 0xC0),
                    record_length, legacy)
    if header_size < _LAS_MIN_HEADER[minor]:
        raise InvalidPointCloud(
            f"{src}: corrupt LAS header (header size {header_size} bytes; LAS 1.{minor} needs at least "
            f"{_LAS_MIN_HEADER[minor]})"
        )
    if minor >= 4:
        if len(raw) < 255:
            raise InvalidPointCloud(f"{src}: truncated LAS 1.4 header ({size} bytes)")
        head.evlr_start, head.n_evlrs, count64 = struct.unpack_from("<QIQ", raw, 235)
        head.point_count = count64 or legacy
    return head


def _check_las_layout(head: _LasHead, size: int, src: str) -> None:
    """Header size, point-data offset, point format and point count × record length against ``size``."""
    if head.header_size > size or head.data_offset > size:
        raise InvalidPointCloud(
            f"{src}: truncated LAS file ({size} bytes, but its header says the point data starts at byte "
            f"{head.data_offset})"
        )
    if head.data_offset < head.header_size:
        raise InvalidPointCloud(
            f"{src}: corrupt LAS header (point data offset {head.data_offset} lies inside the "
            f"{head.header_size}-byte header)"
        )
    least = _LAS_MIN_RECORD.get(head.point_format)
    if least is None:
        raise InvalidPointCloud(f"{src}: unsupported LAS point format {head.point_format} (supported: 0 to 10)")
    if head.record_length < least:
        raise InvalidPointCloud(
            f"{src}: corrupt LAS header (point record length {head.record_length} bytes; point format "
            f"{head.point_format} needs at least {least})"
        )
    if not head.compressed:
        need = head.data_offset + head.point_count * head.record_length
        if need > size:
            have = max(0, (size - head.data_offset) // head.record_length)
            raise InvalidPointCloud(
                f"{src}: truncated LAS file (header says {head.point_count} points, only {have} fit in its "
                f"{size} bytes)"
            )


def _walk_vlrs(head: _LasHead, read_at: ReadAt, src: str) -> dict[tuple[bytes, int], bytes]:
    """Check that the VLRs fit between header and point data; return their bodies by (user id, record id)."""
    room = head.data_offset - head.header_size
    if head.n_vlrs * _VLR_HEADER > room:
        raise InvalidPointCloud(
            f"{src}: corrupt LAS header ({head.n_vlrs} VLRs cannot fit in the {room} bytes between the "
            f"header and the point data)"
        )
    raw = read_at(head.header_size, room)
    found: dict[tuple[bytes, int], bytes] = {}
    pos = 0
    for i in range(head.n_vlrs):
        if pos + _VLR_HEADER > len(raw):
            raise InvalidPointCloud(f"{src}: corrupt LAS file (VLR {i + 1} of {head.n_vlrs} runs past the point data)")
        user = raw[pos + 2 : pos + 18].rstrip(b"\0")
        record_id, length = struct.unpack_from("<HH", raw, pos + 18)
        end = pos + _VLR_HEADER + length
        if end > len(raw):
            raise InvalidPointCloud(
                f"{src}: corrupt LAS file (VLR {i + 1} of {head.n_vlrs} is {length} bytes long and runs past "
                f"the start of the point data)"
            )
        found.setdefault((user, record_id), raw[pos + _VLR_HEADER : end])
        pos = end
    return found


def _check_evlrs(head: _LasHead, read_at: ReadAt, size: int, src: str) -> None:
    """LAS 1.4 extended VLRs: start offset inside the file and every record within it."""
    if head.n_evlrs == 0:
        return
    if head.evlr_start < head.data_offset or head.evlr_start + head.n_evlrs * _EVLR_HEADER > size:
        raise InvalidPointCloud(
            f"{src}: corrupt LAS header ({head.n_evlrs} EVLRs at byte {head.evlr_start} do not fit in the "
            f"{size}-byte file)"
        )
    pos = head.evlr_start
    for i in range(head.n_evlrs):
        raw = read_at(pos, _EVLR_HEADER)
        if len(raw) < _EVLR_HEADER:
            raise InvalidPointCloud(f"{src}: truncated LAS file (EVLR {i + 1} of {head.n_evlrs} is cut off)")
        (length,) = struct.unpack_from("<Q", raw, 20)
        pos += _EVLR_HEADER + length
        if pos > size:
            raise InvalidPointCloud(
                f"{src}: truncated LAS file (EVLR {i + 1} of {head.n_evlrs} is {length} bytes long and runs "
                f"past the end of the {size}-byte file)"
            )


def _laszip_chunk_size(vlrs: dict[tuple[bytes, int], bytes], src: str) -> int:
    """The chunk size of the LASzip VLR (points per chunk; 0xFFFFFFFF = variable)."""
    body = vlrs.get((_LASZIP_USER, _LASZIP_RECORD))
    if body is None:
        raise InvalidPointCloud(f"{src}: corrupt LAZ file (compressed points but no LASzip VLR)")
    if len(body) < 34:
        raise InvalidPointCloud(f"{src}: corrupt LAZ file (LASzip VLR of {len(body)} bytes, at least 34 needed)")
    (chunk_size,) = struct.unpack_from("<I", body, 12)
    (n_items,) = struct.unpack_from("<H", body, 32)
    if len(body) < 34 + 6 * n_items or n_items == 0:
        raise InvalidPointCloud(f"{src}: corrupt LAZ file (LASzip VLR lists {n_items} items in {len(body)} bytes)")
    if chunk_size == 0:
        raise InvalidPointCloud(f"{src}: corrupt LAZ file (LASzip chunk size 0)")
    return int(chunk_size)


def _check_chunk_table(head: _LasHead, chunk_size: int, read_at: ReadAt, size: int, src: str) -> int:
    """The chunk table: its offset after the point data start and inside the file, a plausible count;
    returns the table's byte offset."""
    raw = read_at(head.data_offset, 8)
    if len(raw) < 8:
        raise InvalidPointCloud(f"{src}: truncated LAZ file (it ends inside its header, at byte {size})")
    (table,) = struct.unpack("<q", raw)
    if table == -1:  # written as a stream: the offset is in the last 8 bytes
        (table,) = struct.unpack("<q", read_at(size - 8, 8).rjust(8, b"\0"))
    if table > size - 8:
        raise InvalidPointCloud(
            f"{src}: truncated LAZ file (header says {head.point_count} points; the file is {size} bytes "
            f"but its chunk table lies at byte {table})"
        )
    if table < head.data_offset + 8:
        raise InvalidPointCloud(f"{src}: corrupt LAZ file (chunk table offset {table} precedes the point data)")
    version, n_chunks = struct.unpack("<II", read_at(table, 8))
    most = min(head.point_count, (table - head.data_offset - 8) // head.record_length)  # first point is raw
    if chunk_size != _LASZIP_VARIABLE_CHUNK:
        most = min(most, -(-head.point_count // chunk_size))
    if version != 0 or n_chunks > max(most, 1):
        raise InvalidPointCloud(
            f"{src}: corrupt LAZ file (its chunk table at byte {table} claims {n_chunks} chunks, version "
            f"{version}; at most {max(most, 1)} chunks fit {head.point_count} points in {size} bytes)"
        )
    return table


# layers per LAZ 1.4 item type (point 14, RGB 14, RGB+NIR 14, wave packet 14); extra bytes (14): one per byte
_LAZ_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}


def _laz_items(body: bytes) -> list[tuple[int, int]]:
    """(item type, size) of each item of a LASzip VLR body (already checked to hold them)."""
    (n_items,) = struct.unpack_from("<H", body, 32)
    return [struct.unpack_from("<HH", body, 34 + 6 * i) for i in range(n_items)]


def _check_laz_layers(
    head: _LasHead, body: bytes, table: int, chunks: list[tuple[int, int]], read_at: ReadAt, src: str
) -> None:
    """LAZ 1.4 (layered) chunks: the layer sizes each chunk announces must fit in that chunk's bytes.

    lazrs allocates (and zero-fills) every layer size it reads before reading the layer, so one
    flipped size word costs up to 4 GB per layer; here it costs a 4-byte read per layer.
    """
    items = _laz_items(body)
    if not any(t in _LAZ_LAYERS or t == 14 for t, _ in items):
        return
    n_layers = sum(_LAZ_LAYERS.get(t, size if t == 14 else 0) for t, size in items)
    raw_first = sum(size for _, size in items)
    pos = head.data_offset + 8
    for i, (_, nbytes) in enumerate(chunks):
        if pos + nbytes > table:
            raise InvalidPointCloud(f"{src}: corrupt LAZ file (chunk {i + 1} of {len(chunks)} runs past the chunk table)")
        raw = read_at(pos + raw_first + 4, 4 * n_layers)
        if nbytes == 0:
            continue
        if len(raw) < 4 * n_layers:
            raise InvalidPointCloud(f"{src}: truncated LAZ file (chunk {i + 1} of {len(chunks)} is cut off)")
        layers = sum(struct.unpack(f"<{n_layers}I", raw))
        room = nbytes - raw_first - 4 - 4 * n_layers
        if layers > room:
            raise InvalidPointCloud(
                f"{src}: corrupt LAZ data (chunk {i + 1} of {len(chunks)} announces {layers} bytes of layers "
                f"in {max(room, 0)} bytes)"
            )
        pos += nbytes


def _laz_chunk_table(head: _LasHead, body: bytes, source: Source, data: bytes | None, src: str) -> list[tuple[int, int]]:
    """(points, bytes) per chunk, decoded by lazrs (after the table's offset and count were checked)."""
    import lazrs

    stream = _open_binary(source, data)
    try:
        with _converting(src, "corrupt LAZ chunk table"):
            stream.seek(head.data_offset)
            return [(int(c[0]), int(c[1])) for c in lazrs.read_chunk_table(stream, lazrs.LazVlr(body))]
    finally:
        stream.close()


def _check_las_header(source: Source, data: bytes | None, size: int, src: str) -> None:
    """Refuse, in microseconds and before laspy/lazrs allocate anything, a LAS/LAZ/COPC file whose
    header counts and offsets (point count × record length, VLRs, EVLRs, LAZ chunk table) do not fit
    the ``size`` bytes present."""
    if data is None:
        with open(source, "rb") as fh:  # type: ignore[arg-type]
            return _check_las_header_with(lambda off, n: (fh.seek(off), fh.read(n))[1], source, data, size, src)
    return _check_las_header_with(_read_at(source, data), source, data, size, src)


def _check_las_header_with(read_at: ReadAt, source: Source, data: bytes | None, size: int, src: str) -> None:
    head = _parse_las_head(read_at(0, 375), size, src)
    _check_las_layout(head, size, src)
    vlrs = _walk_vlrs(head, read_at, src)
    _check_evlrs(head, read_at, size, src)
    if head.compressed and head.point_count > 0:
        table = _check_chunk_table(head, _laszip_chunk_size(vlrs, src), read_at, size, src)
        body = vlrs[(_LASZIP_USER, _LASZIP_RECORD)]
        chunks = _laz_chunk_table(head, body, source, data, src)
        held = sum(n for n, _ in chunks)
        if head.point_count > held:  # decoding past the last chunk reads the table as point data
            raise InvalidPointCloud(
                f"{src}: the LAZ point data ends before the {head.point_count} points its header promises "
                f"(its chunk table has room for {held}; truncated or corrupt file, or a header point count "
                f"larger than the file)"
            )
        _check_laz_layers(head, body, table, chunks, read_at, src)


def _iter_las(
    source: Source,
    data: bytes | None,
    src: str,
    fmt: str,
    chunk_size: int,
    drop: tuple[int, ...],
    bounds: BoundsXY | None,
    crs: pyproj.CRS | None,
    meta_extra: dict[str, Any],
) -> Iterator[PointCloud]:
    """Yield filtered chunks; raises InvalidPointCloud when fewer points than promised could be read."""
    size = len(data) if data is not None else Path(source).stat().st_size  # type: ignore[arg-type]
    _check_las_header(source, data, size, src)
    stream = _open_binary(source, data)
    try:
        with _converting(src, f"not a readable {fmt.upper()} file"):
            reader = laspy.open(stream, mode="r", laz_backend=_LAZ, closefd=False)
        with reader:
            header = reader.header
            file_crs, crs_error = _file_crs(header)
            meta = _las_meta(header, fmt, src)
            if crs_error:
                meta["crs_error"] = crs_error
            meta.update(meta_extra)
            out_crs = crs if crs is not None else file_crs
            meta["crs_source"] = "explicit" if crs is not None else ("file" if file_crs else None)
            meta["file_crs"] = file_crs
            has_gps = "gps_time" in header.point_format.dimension_names
            expected = int(header.point_count)
            if expected == 0:
                raise InvalidPointCloud(f"{src}: the file holds no points (header point count is 0)")
            read = dropped = 0
            what = "corrupt LAZ data" if header.are_points_compressed else "corrupt LAS data"
            it = reader.chunk_iterator(chunk_size)
            while True:
                try:
                    points = next(it)
                    if len(points) == 0:
                        break
                    chunk = _record_to_cloud(points, has_gps)
                except StopIteration:
                    break
                except _PASS_THROUGH:
                    raise
                except BaseException as exc:  # noqa: BLE001 - lazrs panics are BaseExceptions
                    if "fill whole buffer" in str(exc) or "UnexpectedEof" in str(exc):
                        raise InvalidPointCloud(
                            f"{src}: the {fmt.upper()} point data ends before the {expected} points its "
                            f"header promises (truncated or corrupt file, or a header point count larger "
                            f"than the file); decoding failed after {read} points"
                        ) from exc
                    raise _as_invalid(
                        exc, src, f"{what} (header says {expected} points, decoding failed after {read})"
                    ) from exc
                read += len(chunk)
                keep = _drop_mask(chunk.classification, drop)
                if keep is not None:
                    dropped += int((~keep).sum())
                keep = _apply_bounds(keep, chunk.xyz, bounds)
                if keep is not None:
                    chunk = _subset(chunk, keep)
                _check_finite(chunk.xyz, src)
                chunk.crs = out_crs
                meta["points_read"] = read
                meta["points_dropped"] = dropped
                chunk.meta = meta
                yield chunk
                if read >= expected:
                    break
            if read < expected:
                raise InvalidPointCloud(
                    f"{src}: truncated {fmt.upper()} stream (header says {expected} points, "
                    f"only {read} could be read)"
                )
    finally:
        stream.close()


def _empty_cloud(with_gps: bool, crs: pyproj.CRS | None, meta: dict[str, Any]) -> PointCloud:
    return PointCloud(
        xyz=np.empty((0, 3), np.float64),
        intensity=np.empty(0, np.float32),
        classification=np.empty(0, np.uint8),
        gps_time=np.empty(0, np.float64) if with_gps else None,
        crs=crs,
        meta=meta,
    )


def _read_las(
    source: Source,
    data: bytes | None,
    src: str,
    fmt: str,
    drop: tuple[int, ...],
    bounds: BoundsXY | None,
    crs: pyproj.CRS | None,
    chunk_size: int = 100_000,
) -> PointCloud:
    parts = list(_iter_las(source, data, src, fmt, chunk_size, drop, bounds, crs, {"bounds_query": bounds}))
    if not parts:  # pragma: no cover - the iterator raises before yielding nothing
        raise InvalidPointCloud(f"{src}: no points could be read")
    pc = _concat(parts)
    pc.meta["points_returned"] = len(pc)
    return pc


def _read_copc(
    source: Source,
    data: bytes | None,
    src: str,
    drop: tuple[int, ...],
    bounds: BoundsXY | None,
    crs: pyproj.CRS | None,
) -> PointCloud:
    if bounds is None:
        return _read_las(source, data, src, "copc", drop, None, crs)
    _check_las_header(source, data, len(data) if data is not None else Path(source).stat().st_size, src)  # type: ignore[arg-type]
    stream = _open_binary(source, data)
    try:
        with _converting(src, "not a readable COPC file"):
            reader = laspy.CopcReader(stream, close_fd=False)
        header = reader.header
        if int(header.point_count) == 0:
            raise InvalidPointCloud(f"{src}: the file holds no points (header point count is 0)")
        file_crs, crs_error = _file_crs(header)
        meta = _las_meta(header, "copc", src)
        if crs_error:
            meta["crs_error"] = crs_error
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        query = _CopcBounds(mins=np.array([xmin, ymin]), maxs=np.array([xmax, ymax]))
        with _converting(src, "corrupt COPC data in the bounds query"):
            points = reader.query(bounds=query)
            has_gps = "gps_time" in header.point_format.dimension_names
            pc = _record_to_cloud(points, has_gps)
    finally:
        stream.close()
    keep = _drop_mask(pc.classification, drop)
    dropped = 0 if keep is None else int((~keep).sum())
    read = len(pc)
    if keep is not None:
        pc = _subset(pc, keep)
    _check_finite(pc.xyz, src)
    meta.update(
        bounds_query=bounds,
        points_read=read,
        points_dropped=dropped,
        points_returned=len(pc),
        crs_source="explicit" if crs is not None else ("file" if file_crs else None),
        file_crs=file_crs,
    )
    pc.crs = crs if crs is not None else file_crs
    pc.meta = meta
    return pc


# ----------------------------------------------------------------------------------------------------
# PLY / PCD


def _finish_plain(
    xyz: np.ndarray,
    intensity: np.ndarray | None,
    src: str,
    fmt: str,
    bounds: BoundsXY | None,
    crs: pyproj.CRS | None,
    meta_extra: dict[str, Any],
) -> PointCloud:
    n = len(xyz)
    if n == 0:
        raise InvalidPointCloud(f"{src}: the {fmt.upper()} file holds no points")
    _check_finite(xyz, src)
    pc = PointCloud(xyz=xyz, intensity=intensity, crs=crs)
    keep = _apply_bounds(None, xyz, bounds)
    if keep is not None:
        pc = _subset(pc, keep)
    pc.meta = {
        "format": fmt,
        "source": src,
        "header_point_count": n,
        "points_read": n,
        "points_dropped": 0,
        "points_returned": len(pc),
        "creation_date": None,
        "gps_time_type": None,
        "crs_source": "explicit" if crs is not None else None,
        "file_crs": None,
        "bounds_query": bounds,
        **meta_extra,
    }
    return pc


_PLY_SIZES = {
    **dict.fromkeys(("char", "int8", "uchar", "uint8"), 1),
    **dict.fromkeys(("short", "int16", "ushort", "uint16"), 2),
    **dict.fromkeys(("int", "int32", "uint", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


def _check_ply_size(head: bytes, size: int, src: str) -> None:
    """Refuse a PLY whose header promises more rows than its body can hold (before any allocation)."""
    end = head.find(b"end_header")
    if end < 0 and size > len(head):
        raise InvalidPointCloud(f"{src}: corrupt PLY file (no end_header in its first {len(head)} bytes)")
    if end < 0:
        return  # no complete header in a small file: let plyfile report it
    body_start = head.find(b"\n", end)
    if body_start < 0:
        return
    body = size - body_start - 1
    ascii_fmt = False
    count = 0
    per_row = 0
    elements: list[tuple[str, int, int]] = []
    name = ""
    for raw in head[:end].decode("ascii", "replace").splitlines():
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) > 1:
            ascii_fmt = parts[1] == "ascii"
        elif parts[0] == "element" and len(parts) >= 3:
            if not parts[2].isdigit():
                raise InvalidPointCloud(
                    f"{src}: corrupt PLY header (element {parts[1]!r} count {parts[2]!r} is not a non-negative integer)"
                )
            if name:
                elements.append((name, count, per_row))
            name, count, per_row = parts[1], int(parts[2]), 0
        elif parts[0] == "property" and len(parts) >= 3:
            if ascii_fmt:
                per_row += 2  # at least one digit and a separator per value
            elif parts[1] == "list" and len(parts) >= 5:
                per_row += _PLY_SIZES.get(parts[2], 1)
            else:
                per_row += _PLY_SIZES.get(parts[1], 1)
    if name:
        elements.append((name, count, per_row))
    need = sum(c * r for _, c, r in elements)
    if need > body:
        counts = ", ".join(f"{c} {n}" for n, c, _ in elements)
        raise InvalidPointCloud(
            f"{src}: truncated PLY file (header says {counts}: at least {need} bytes of data, "
            f"but only {max(body, 0)} follow the header)"
        )


def _read_ply_data(stream: BinaryIO, data: bytes | None, src: str) -> plyfile.PlyData:
    """Parse a PLY file; binary bytes held in memory are decoded with one ``np.frombuffer`` per element.

    plyfile memory-maps real files, but for an in-memory stream (an HTTP upload) it falls back to a
    per-value Python loop (about 1 s for 100k vertices). When no element before or including the
    last needed one has list properties, the element blocks sit at fixed offsets, so we slice them
    directly; anything else goes through plyfile unchanged.
    """
    if data is None:
        return plyfile.PlyData.read(stream)
    header = plyfile.PlyData._parse_header(stream)  # noqa: SLF001 - public read() does the same
    if header.text or any(isinstance(p, plyfile.PlyListProperty) for el in header.elements for p in el.properties):
        stream.seek(0)
        return plyfile.PlyData.read(stream)
    offset = stream.tell()
    for el in header.elements:
        dtype = el.dtype(header.byte_order)
        need = dtype.itemsize * el.count
        if offset + need > len(data):
            raise InvalidPointCloud(
                f"{src}: truncated PLY body: element '{el.name}' needs {need} bytes, only {max(len(data) - offset, 0)} remain"
            )
        el.data = np.frombuffer(data, dtype=dtype, count=el.count, offset=offset)
        offset += need
    return header


def _read_ply(
    source: Source, data: bytes | None, src: str, bounds: BoundsXY | None, crs: pyproj.CRS | None
) -> PointCloud:
    size = len(data) if data is not None else Path(source).stat().st_size  # type: ignore[arg-type]
    _check_ply_size(_head(source, data, 65536), size, src)
    stream = _open_binary(source, data)
    try:
        with _converting(src, "not a readable PLY file (corrupt or truncated)"):
            ply = _read_ply_data(stream, data, src)
            names = [el.name for el in ply.elements]
            if "vertex" not in names:
                raise InvalidPointCloud(f"{src}: PLY file has no 'vertex' element (elements: {names})")
            vertex = ply["vertex"].data
            props = {p.lower(): p for p in (vertex.dtype.names or ())}
            missing = [a for a in ("x", "y", "z") if a not in props]
            if missing:
                raise InvalidPointCloud(
                    f"{src}: PLY vertices lack the coordinate field(s) {', '.join(missing)} "
                    f"(fields present: {', '.join(vertex.dtype.names or ()) or 'none'})"
                )
            xyz = np.empty((len(vertex), 3), dtype=np.float64)
            for i, a in enumerate("xyz"):
                xyz[:, i] = vertex[props[a]]
            intensity = None
            for cand in _INTENSITY_NAMES:
                if cand in props:
                    intensity = np.asarray(vertex[props[cand]], dtype=np.float32)
                    break
            extra = {"ply_text": bool(ply.text), "ply_byte_order": ply.byte_order}
    finally:
        stream.close()
    return _finish_plain(xyz, intensity, src, "ply", bounds, crs, extra)


_PCD_HEADER_LINES = 10  # pypcd4 stops reading the header after DATA or this many non-comment lines
_PCD_SIZES = (1, 2, 4, 8)
_PCD_MAX_COUNT = 1 << 16  # values per field
_LZF_MAX_RATIO = 90  # an LZF back-reference (3 bytes) expands to at most 264 bytes


def _pcd_header(head: bytes, size: int, src: str) -> tuple[dict[str, list[str]], int] | None:
    """PCD header keys → values and the byte offset where the data starts; None when a small file
    ends inside its header (pypcd4 reports it). Refuses a header without DATA where pypcd4 looks."""
    keys: dict[str, list[str]] = {}
    pos = lines = 0
    while lines < _PCD_HEADER_LINES:
        nl = head.find(b"\n", pos)
        if nl < 0:
            if size > len(head):
                raise InvalidPointCloud(f"{src}: corrupt PCD header (no DATA line in its first {len(head)} bytes)")
            return None
        line = head[pos:nl].decode("utf-8", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        lines += 1
        parts = line.split()
        keys[parts[0].upper()] = parts[1:]
        if parts[0].upper() == "DATA":
            return keys, pos
    raise InvalidPointCloud(f"{src}: corrupt PCD header (no DATA line among its first {_PCD_HEADER_LINES} header lines)")


def _pcd_ints(keys: dict[str, list[str]], name: str, default: list[int] | None, src: str) -> list[int]:
    if name not in keys:
        if default is None:
            raise InvalidPointCloud(f"{src}: corrupt PCD header (no {name} line)")
        return default
    try:
        values = [int(v) for v in keys[name]]
    except ValueError:
        raise InvalidPointCloud(f"{src}: corrupt PCD header ({name} {' '.join(keys[name])!r} is not integers)") from None
    if any(v < 0 for v in values):
        raise InvalidPointCloud(f"{src}: corrupt PCD header (negative {name})")
    return values


def _pcd_layout(keys: dict[str, list[str]], src: str) -> tuple[int, int, int]:
    """(points, bytes per point, values per point) from a PCD header, checked for consistency."""
    fields = keys.get("FIELDS", [])
    sizes = _pcd_ints(keys, "SIZE", None, src)
    counts = _pcd_ints(keys, "COUNT", [1] * len(fields), src)
    if not fields or not (len(fields) == len(sizes) == len(counts) == len(keys.get("TYPE", []))):
        raise InvalidPointCloud(
            f"{src}: corrupt PCD header (FIELDS, SIZE, TYPE and COUNT must list the same number of entries: "
            f"{len(fields)}, {len(sizes)}, {len(keys.get('TYPE', []))}, {len(counts)})"
        )
    if any(s not in _PCD_SIZES for s in sizes) or any(not 1 <= c <= _PCD_MAX_COUNT for c in counts):
        raise InvalidPointCloud(f"{src}: corrupt PCD header (SIZE {sizes} or COUNT {counts} out of range)")
    width = _pcd_ints(keys, "WIDTH", [0], src)[:1] or [0]
    height = _pcd_ints(keys, "HEIGHT", [1], src)[:1] or [1]
    points = (_pcd_ints(keys, "POINTS", [width[0] * height[0]], src)[:1] or [0])[0]
    return points, sum(s * c for s, c in zip(sizes, counts, strict=True)), sum(counts)


def _check_pcd_header(head: bytes, read_at: ReadAt, size: int, src: str) -> None:
    """Refuse a PCD whose POINTS × row size (or compressed sizes) do not fit the bytes present."""
    parsed = _pcd_header(head, size, src)
    if parsed is None:
        return  # no DATA line where pypcd4 looks: pypcd4 reports it
    keys, start = parsed
    points, row, values = _pcd_layout(keys, src)
    body = size - start
    encoding = (keys.get("DATA") or [""])[0].lower()
    if encoding == "binary" and points * row > body:
        raise InvalidPointCloud(
            f"{src}: truncated PCD data (header says {points} points, only {max(body, 0) // max(row, 1)} fit in "
            f"the {max(body, 0)} bytes that follow the header)"
        )
    if encoding == "ascii" and points * values * 2 - 1 > body:
        raise InvalidPointCloud(
            f"{src}: truncated PCD data (header says {points} points of {values} values, only {body} bytes follow)"
        )
    if encoding == "binary_compressed" and points > 0:
        raw = read_at(start, 8)
        if len(raw) < 8:
            raise InvalidPointCloud(f"{src}: truncated PCD data (no compressed-size words after the header)")
        packed, unpacked = struct.unpack("<II", raw)
        if packed > body - 8 or unpacked < points * row or unpacked > packed * _LZF_MAX_RATIO + 64:
            raise InvalidPointCloud(
                f"{src}: corrupt PCD data (binary_compressed: {packed} compressed bytes of {body - 8} present "
                f"should hold {unpacked} bytes, and {points} points need {points * row})"
            )


def _read_pcd(
    source: Source, data: bytes | None, src: str, bounds: BoundsXY | None, crs: pyproj.CRS | None
) -> PointCloud:
    size = len(data) if data is not None else Path(source).stat().st_size  # type: ignore[arg-type]
    _check_pcd_header(_head(source, data, 65536), _read_at(source, data), size, src)
    stream = _open_binary(source, data)
    try:
        with _converting(src, "not a readable PCD file (corrupt or truncated)"):
            pcd = pypcd4.PointCloud.from_fileobj(stream)  # type: ignore[arg-type]
            md = pcd.metadata
            fields = list(md.fields)
            missing = [a for a in ("x", "y", "z") if a not in fields]
            if missing:
                raise InvalidPointCloud(
                    f"{src}: PCD file lacks the coordinate field(s) {', '.join(missing)} "
                    f"(fields present: {', '.join(fields) or 'none'})"
                )
            got = len(pcd.pc_data)
            if got != int(md.points):
                raise InvalidPointCloud(
                    f"{src}: truncated PCD data (header says {md.points} points, only {got} could be read)"
                )
            arr = pcd.pc_data
            xyz = np.empty((got, 3), dtype=np.float64)
            for i, a in enumerate("xyz"):
                xyz[:, i] = arr[a]
            intensity = None
            lower = {f.lower(): f for f in fields}
            for cand in _INTENSITY_NAMES:
                if cand in lower:
                    intensity = np.asarray(arr[lower[cand]], dtype=np.float32)
                    break
            extra = {"pcd_encoding": md.data.value, "pcd_fields": tuple(fields)}
    finally:
        stream.close()
    return _finish_plain(xyz, intensity, src, "pcd", bounds, crs, extra)


# ----------------------------------------------------------------------------------------------------
# public readers


def _explicit_crs(crs: pyproj.CRS | str | int | None, src: str) -> pyproj.CRS | None:
    if crs is None:
        return None
    if isinstance(crs, pyproj.CRS):
        return crs
    try:
        return pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise InvalidPointCloud(
            f"{src}: the CRS given explicitly ({crs!r}) is not understood: {exc}"
        ) from exc


def read_point_cloud(
    source: Source,
    *,
    fmt: str | None = None,
    crs: pyproj.CRS | str | int | None = None,
    drop_classes: Iterable[int] = NOISE_CLASSES,
    bounds: BoundsXY | None = None,
    name: str | None = None,
) -> PointCloud:
    """Read a PLY/PCD/LAS/LAZ/COPC file (path or raw bytes) into a :class:`PointCloud`.

    ``xyz`` stays in the file's CRS units. ``fmt`` overrides format sniffing; ``crs`` overrides the
    file's CRS; ``drop_classes`` are ASPRS classes removed at read time; ``bounds``
    (xmin, ymin, xmax, ymax) in file units keeps only points inside (a COPC octree query for COPC);
    ``name`` labels a bytes source in messages (e.g. the upload's filename).
    Raises InvalidPointCloud (UnsupportedFormat for unknown formats).
    """
    src = _source_name(source, name)
    data = _load_bytes(source, src)
    head = _head(source, data)
    if fmt is not None:
        fmt = fmt.lower().lstrip(".")
        if fmt not in FORMATS:
            raise UnsupportedFormat(f"{src}: unknown format {fmt!r} (supported: {', '.join(FORMATS)})")
    else:
        fmt = sniff_format(head)
        if fmt is None:
            raise UnsupportedFormat(
                f"{src}: unsupported or unrecognised point-cloud format (first bytes {head[:8]!r}); "
                "supported: PLY, PCD, LAS, LAZ, COPC"
            )
    explicit = _explicit_crs(crs, src)
    drop = tuple(int(c) for c in drop_classes)
    if bounds is not None:
        bounds = tuple(float(b) for b in bounds)  # type: ignore[assignment]
        if len(bounds) != 4 or not (bounds[0] <= bounds[2] and bounds[1] <= bounds[3]):
            raise ValueError(f"bounds must be (xmin, ymin, xmax, ymax), got {bounds}")
    if fmt == "ply":
        return _read_ply(source, data, src, bounds, explicit)
    if fmt == "pcd":
        return _read_pcd(source, data, src, bounds, explicit)
    if fmt == "copc":
        return _read_copc(source, data, src, drop, bounds, explicit)
    return _read_las(source, data, src, fmt, drop, bounds, explicit)


def iter_las_chunks(
    path: str | os.PathLike | bytes,
    *,
    chunk_size: int = 1_000_000,
    drop_classes: Iterable[int] = NOISE_CLASSES,
    bounds: BoundsXY | None = None,
    name: str | None = None,
) -> Iterator[PointCloud]:
    """Stream a LAS/LAZ/COPC file as PointCloud chunks of at most ``chunk_size`` points (file CRS units).

    Noise classes are dropped per chunk; the ``meta`` dict is shared by all chunks and holds running
    counts. Raises InvalidPointCloud (possibly after some chunks were yielded) on truncation/corruption.
    """
    src = _source_name(path, name)
    data = _load_bytes(path, src)
    fmt = sniff_format(_head(path, data))
    if fmt not in ("las", "laz", "copc"):
        raise UnsupportedFormat(f"{src}: not a LAS/LAZ/COPC file")
    drop = tuple(int(c) for c in drop_classes)
    yield from _iter_las(path, data, src, fmt, chunk_size, drop, bounds, None, {"bounds_query": bounds})


def las_info(path: str | os.PathLike) -> LasInfo:
    """Read only the header of a LAS/LAZ/COPC file (no point decompression)."""
    src = str(path)
    _load_bytes(path, src)
    p = Path(path)
    fmt = sniff_format(_head(p, None))
    if fmt not in ("las", "laz", "copc"):
        raise UnsupportedFormat(f"{src}: not a LAS/LAZ/COPC file")
    _check_las_header(p, None, p.stat().st_size, src)
    with _converting(src, f"not a readable {fmt.upper()} header"):
        with laspy.open(p, mode="r", laz_backend=_LAZ) as reader:
            h = reader.header
    crs, _ = _file_crs(h)
    mins, maxs = h.mins, h.maxs
    return LasInfo(
        path=p,
        point_count=int(h.point_count),
        bounds=(
            float(mins[0]),
            float(mins[1]),
            float(mins[2]),
            float(maxs[0]),
            float(maxs[1]),
            float(maxs[2]),
        ),
        crs=crs,
        creation_date=_creation_date(h),
        gps_time_type=_gps_time_type(h),
        size_bytes=p.stat().st_size,
        format=fmt,
        version=str(h.version),
        point_format=int(h.point_format.id),
    )


GPS_EPOCH = _dt.datetime(1980, 1, 6, tzinfo=_dt.timezone.utc)
GPS_LEAP_DATES = tuple(_dt.datetime(y, m, 1, tzinfo=_dt.timezone.utc) for y, m in (
    (1981, 7), (1982, 7), (1983, 7), (1985, 7), (1988, 1), (1990, 1), (1991, 1), (1992, 7), (1993, 7), (1994, 7),
    (1996, 1), (1997, 7), (1999, 1), (2006, 1), (2009, 1), (2012, 7), (2015, 7), (2017, 1)))
"""UTC instants at which a leap second had just been inserted since the GPS epoch (IERS Bulletin C; GPS − UTC =
18 s since 2017-01-01, none announced since). A later leap second needs a new entry here."""


def gps_to_utc(adjusted_standard_s: float) -> _dt.datetime:
    """UTC instant of an adjusted standard GPS time (GPS seconds − 1e9): GPS epoch 1980-01-06 + (t + 1e9) s, less
    the leap seconds inserted since then (:data:`GPS_LEAP_DATES`, 18 s from 2017-01-01 on)."""
    gps = GPS_EPOCH + _dt.timedelta(seconds=float(adjusted_standard_s) + 1e9)
    # At the UTC instant d_k (the k-th leap, k = 1, 2, ...) GPS − UTC becomes k s, so GPS clocks read d_k + k s.
    leap = sum(1 for k, d in enumerate(GPS_LEAP_DATES, start=1) if gps >= d + _dt.timedelta(seconds=k))
    return gps - _dt.timedelta(seconds=leap)


def las_gps_date(path: str | os.PathLike) -> str | None:
    """Acquisition date (ISO, UTC) of a LAS/LAZ file from the median GPS time of its first chunk of 200,000
    points, read as adjusted standard GPS time (:func:`gps_to_utc`); None when it has no GPS time."""
    for pc in iter_las_chunks(path, chunk_size=200_000, drop_classes=()):
        if pc.gps_time is None or len(pc.gps_time) == 0:
            return None
        return gps_to_utc(float(np.median(pc.gps_time))).date().isoformat()
    return None


# ----------------------------------------------------------------------------------------------------
# writers


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InvalidPointCloud(f"xyz must have shape (N, 3), got {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise InvalidPointCloud("xyz contains NaN or inf; refusing to write")
    return xyz


def _check_len(arr: Any, n: int, what: str) -> np.ndarray | None:
    if arr is None:
        return None
    a = np.asarray(arr)
    if a.shape != (n,):
        raise InvalidPointCloud(f"{what} must have shape ({n},), got {a.shape}")
    return a


def write_las(
    path: str | os.PathLike,
    xyz: np.ndarray,
    *,
    crs: pyproj.CRS | str | int | None,
    classification: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    gps_time: np.ndarray | None = None,
    return_number: np.ndarray | None = None,
    number_of_returns: np.ndarray | None = None,
    scale: float = 0.01,
    point_format: int = 6,
    gps_time_type: str = "adjusted_standard",
    creation_date: _dt.date | None = None,
) -> None:
    """Write a LAS (``.las``) or LAZ (``.laz``, lazrs) file.

    ``xyz`` (N, 3) float64 in ``crs`` units, stored with ``scale`` (default 0.01) and per-axis offsets
    from the data's minimum. ``point_format`` 6 (LAS 1.4, CRS as a WKT VLR) or 1/3 (LAS 1.2, CRS as
    GeoTIFF keys, WKT VLR when the CRS has no GeoTIFF form); ``crs=None`` writes no CRS.
    ``classification`` uint8 (0..31 for formats 1/3); ``intensity`` 0..65535; ``gps_time`` seconds
    (``gps_time_type`` "adjusted_standard" or "week"); returns 1-based counts; ``creation_date``
    defaults to today (pass one for byte-reproducible files).
    """
    if gps_time_type not in ("adjusted_standard", "week"):
        raise ValueError(f"gps_time_type must be 'adjusted_standard' or 'week', got {gps_time_type!r}")
    if point_format not in (1, 3, 6):
        raise ValueError(f"point_format must be 1, 3 or 6, got {point_format}")
    xyz = _check_xyz(xyz)
    n = len(xyz)
    path = Path(path)
    version = "1.4" if point_format >= 6 else "1.2"
    header = laspy.LasHeader(point_format=point_format, version=version)
    mins = xyz.min(axis=0) if n else np.zeros(3)
    maxs = xyz.max(axis=0) if n else np.zeros(3)
    offsets = np.floor(mins)
    header.offsets = offsets
    header.scales = np.array([scale, scale, scale], dtype=np.float64)
    if n and np.any((maxs - offsets) / scale > np.iinfo(np.int32).max):
        raise InvalidPointCloud(f"extent too large for scale {scale}: max - offset = {maxs - offsets}")
    header.global_encoding.gps_time_type = (
        laspy.header.GpsTimeType.STANDARD
        if gps_time_type == "adjusted_standard"
        else laspy.header.GpsTimeType.WEEK_TIME
    )
    header.creation_date = creation_date if creation_date is not None else _dt.date.today()
    if crs is not None:
        crs_obj = pyproj.CRS.from_user_input(crs)
        try:
            header.add_crs(crs_obj)
        except Exception:  # GeoTIFF keys cannot express this CRS: fall back to a WKT VLR
            header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(crs_obj.to_wkt()))
    las = laspy.LasData(header)
    las.x = xyz[:, 0]
    las.y = xyz[:, 1]
    las.z = xyz[:, 2]
    cls = _check_len(classification, n, "classification")
    if cls is not None:
        las.classification = cls.astype(np.uint8)
    inten = _check_len(intensity, n, "intensity")
    if inten is not None:
        las.intensity = np.clip(np.round(inten), 0, 65535).astype(np.uint16)
    gps = _check_len(gps_time, n, "gps_time")
    if gps is not None:
        las.gps_time = gps.astype(np.float64)
    rn = _check_len(return_number, n, "return_number")
    if rn is not None:
        las.return_number = rn.astype(np.uint8)
    nr = _check_len(number_of_returns, n, "number_of_returns")
    if nr is not None:
        las.number_of_returns = nr.astype(np.uint8)
    elif rn is not None:
        las.number_of_returns = rn.astype(np.uint8)
    compress = path.suffix.lower() == ".laz"
    las.write(str(path), do_compress=compress, laz_backend=_LAZ if compress else None)


def _point_columns(xyz: np.ndarray, intensity: np.ndarray | None, double: bool) -> list[tuple[str, np.ndarray]]:
    """The named columns a PLY or PCD writer stores: x, y, z (N,) float32 (``double``: float64) and, when given,
    intensity (N,) float32."""
    xyz = _check_xyz(xyz)
    ftype = np.float64 if double else np.float32
    columns = [(axis, xyz[:, i].astype(ftype)) for i, axis in enumerate("xyz")]
    inten = _check_len(intensity, len(xyz), "intensity")
    if inten is not None:
        columns.append(("intensity", inten.astype(np.float32)))
    return columns


def write_ply(
    path: str | os.PathLike,
    xyz: np.ndarray,
    *,
    intensity: np.ndarray | None = None,
    binary: bool = True,
    big_endian: bool = False,
    double: bool = False,
) -> None:
    """Write a PLY vertex file: x/y/z float32 (``double=True``: float64), optional float32 intensity.

    ``binary=False`` writes ASCII; ``big_endian`` picks binary_big_endian.
    """
    columns = _point_columns(xyz, intensity, double)
    arr = np.empty(len(xyz), dtype=[(name, a.dtype) for name, a in columns])
    for name, a in columns:
        arr[name] = a
    el = plyfile.PlyElement.describe(arr, "vertex")
    order = ">" if big_endian else "<"
    plyfile.PlyData([el], text=not binary, byte_order=order).write(str(path))


def write_pcd(
    path: str | os.PathLike,
    xyz: np.ndarray,
    *,
    intensity: np.ndarray | None = None,
    binary: bool = True,
    double: bool = False,
) -> None:
    """Write a PCD v0.7 file (as PCL/ROS do): x/y/z float32 (``double=True``: float64), optional intensity.

    ``binary=False`` writes ASCII.
    """
    columns = _point_columns(xyz, intensity, double)
    pcd = pypcd4.PointCloud.from_points([a for _, a in columns], [name for name, _ in columns],
                                        [a.dtype.type for _, a in columns])
    enc = pypcd4.Encoding.BINARY if binary else pypcd4.Encoding.ASCII
    pcd.save(Path(path), encoding=enc)

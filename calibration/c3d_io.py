"""Marker files on disk: C3D (through ezc3d) and TRC (OpenSim's text format).

This module reads and writes *raw* marker tables, in the file's own labels,
units and rate; matching to a layout, unit conversion, resampling and gap
filling live in ``facestream.calibration.recordings``.

C3D safety. ezc3d is a C++ library; a badly truncated or corrupt file can
crash the interpreter instead of raising. So before a file reaches ezc3d,
``check_c3d_structure`` reads the 512-byte header and walks the parameter
section itself: the magic byte, the processor type, every parameter record's
offset chain and data size must lie inside the file, and the file must be
long enough for the frames the header announces. Anything else is a
``MarkerFileError`` naming the file.

Missing samples. C3D marks an occluded marker by a negative residual; ezc3d
gives NaN coordinates for those, and so do we. TRC leaves the fields empty;
we read those (and literal ``NaN``) as NaN and write NaN as empty fields.

Writes are atomic: the file is written to a temporary name in the same
folder and moved over the target with ``os.replace``, so a crash never leaves
a half-written file under the final name.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facestream.calibration.atomic_file import atomic_path, atomic_write_bytes
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MarkerFileError",
    "RecordingError",
    "RawMarkers",
    "read_marker_file",
    "read_c3d",
    "read_trc",
    "write_c3d",
    "write_trc",
    "check_c3d_structure",
    "atomic_write_bytes",
]

_BLOCK = 512
_PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}


class RecordingError(ValueError):
    """A recording cannot be used: bad file, unknown label, no data. Names the file.

    Re-exported as ``facestream.calibration.recordings.RecordingError``.
    """


class MarkerFileError(RecordingError):
    """A marker file is unreadable, truncated or malformed; the message names the file."""


@dataclass(frozen=True, eq=False)
class RawMarkers:
    """Marker trajectories exactly as a file holds them.

    Parameters
    ----------
    path : Path or None
    format : str
        ``"c3d"`` or ``"trc"``.
    labels : tuple of str, length n_markers
        Labels as stored (vendor prefixes included).
    rate_hz : float
        Point sampling rate.
    positions : ndarray, shape (n_frames, n_markers, 3)
        float64 coordinates in ``units``; NaN = missing.
    units : str
        Length unit as declared by the file (``"mm"``, ``"m"``, ``"cm"``...).
    first_frame : int
        Index of the first frame in the capture (1-based, as vendors count).
    analog_channels : int
        Number of analog channels carried by the file (0 for TRC).
    warnings : tuple of str
        Oddities that did not stop the read (a header announcing more frames
        than the file holds...).
    """

    path: Path | None
    format: str
    labels: tuple[str, ...]
    rate_hz: float
    positions: NDArray[np.float64]
    units: str
    first_frame: int = 1
    analog_channels: int = 0
    warnings: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_markers(self) -> int:
        return len(self.labels)


# --------------------------------------------------------------------------- C3D


def _read_float(b: bytes, processor: str) -> float:
    if processor == "mips":
        return float(struct.unpack(">f", b)[0])
    if processor == "dec":
        # DEC F-float: the two 16-bit words are swapped relative to IEEE
        # little-endian and the exponent bias is larger by 2 (factor 4).
        if b[1] == 0 and b[0] == 0:
            return 0.0
        return float(struct.unpack("<f", bytes((b[2], b[3], b[0], b[1])))[0]) / 4.0
    return float(struct.unpack("<f", b)[0])


def check_c3d_structure(path: Path, data: bytes | None = None) -> dict[str, float]:
    """Validate a C3D file's framing before it is handed to ezc3d.

    Parameters
    ----------
    path : Path
        The file (named in error messages).
    data : bytes, optional
        Its content, if already read.

    Returns
    -------
    dict
        Header facts: ``n_points``, ``first_frame``, ``last_frame``,
        ``rate_hz``, ``analog_per_frame``, ``processor`` code.

    Raises
    ------
    MarkerFileError
        When the header, the parameter section or the data section is
        inconsistent with the file size, or a magic number is wrong.
    """
    if data is None:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise MarkerFileError(f"{path}: cannot read: {exc.strerror}") from None
    size = len(data)
    if size < _BLOCK:
        raise MarkerFileError(
            f"{path}: not a C3D file or truncated: {size} bytes, the header alone is 512"
        )
    if data[1] != 0x50:
        raise MarkerFileError(f"{path}: not a C3D file (byte 2 is {data[1]}, expected 80)")
    param_block = data[0]
    param_start = (param_block - 1) * _BLOCK
    if param_block < 2 or param_start + 4 > size:
        raise MarkerFileError(
            f"{path}: truncated or corrupt: parameter section at block {param_block} "
            f"is outside the {size}-byte file"
        )
    proc_code = data[param_start + 3]
    if proc_code not in _PROCESSORS:
        raise MarkerFileError(f"{path}: corrupt parameter header (processor type {proc_code})")
    proc = _PROCESSORS[proc_code]
    u16 = ">H" if proc == "mips" else "<H"
    i16 = ">h" if proc == "mips" else "<h"

    def word(i: int) -> int:  # 1-based header word, as the C3D manual counts
        return int(struct.unpack_from(u16, data, 2 * (i - 1))[0])

    n_points = word(2)
    analog_per_frame = word(3)
    first_frame = word(4)
    last_frame = word(5)
    scale = _read_float(data[12:16], proc)
    data_block = word(9)
    rate_hz = _read_float(data[20:24], proc)
    n_param_blocks = data[param_start + 2]
    param_end = min(size, param_start + max(n_param_blocks, 1) * _BLOCK)
    if param_start + n_param_blocks * _BLOCK > size:
        raise MarkerFileError(
            f"{path}: truncated: the parameter section needs {n_param_blocks} blocks "
            f"({param_start + n_param_blocks * _BLOCK} bytes), the file has {size}"
        )
    # Walk the parameter records: each offset must point forward and stay
    # inside the section, each parameter's data must fit before the next.
    pos = param_start + 4
    n_records = 0
    groups: dict[int, str] = {}
    frame_params: dict[tuple[int, str], int] = {}
    while pos + 2 <= param_end:
        nchar = struct.unpack_from("b", data, pos)[0]
        if nchar == 0:
            break
        gid = struct.unpack_from("b", data, pos + 1)[0]
        name_end = pos + 2 + abs(nchar)
        if name_end + 2 > param_end:
            raise MarkerFileError(
                f"{path}: corrupt parameter section (record at byte {pos} overruns it)"
            )
        name = data[pos + 2 : name_end]
        if not all(32 <= c < 127 for c in name):
            raise MarkerFileError(
                f"{path}: corrupt parameter section (bad name bytes at byte {pos + 2})"
            )
        offset = struct.unpack_from(i16, data, name_end)[0]
        nxt = name_end + offset
        if gid < 0:
            groups[-gid] = name.decode().upper()
        if gid > 0:
            p = name_end + 2
            if p + 2 > param_end:
                raise MarkerFileError(f"{path}: corrupt parameter {name.decode()!r}")
            ptype = struct.unpack_from("b", data, p)[0]
            ndims = data[p + 1]
            if ptype not in (-1, 1, 2, 4) or ndims > 7 or p + 2 + ndims > param_end:
                raise MarkerFileError(
                    f"{path}: corrupt parameter {name.decode()!r} (type {ptype}, {ndims} dims)"
                )
            dims = data[p + 2 : p + 2 + ndims]
            nbytes = abs(ptype) * math.prod(dims)
            if p + 2 + ndims + nbytes > param_end or (offset != 0 and p + 2 + ndims + nbytes > nxt):
                raise MarkerFileError(
                    f"{path}: corrupt parameter {name.decode()!r} (data overruns record)"
                )
            if name.decode().upper() in ("FRAMES", "LONG_FRAMES") and ndims == 0:
                fmt = {2: u16, 4: None, 1: "B", -1: None}[ptype]
                start = p + 2
                raw = data[start : start + abs(ptype)]
                value = _read_float(raw, proc) if fmt is None else struct.unpack(fmt, raw)[0]
                frame_params[(gid, name.decode().upper())] = int(value)
        n_records += 1
        if offset == 0:
            break
        if offset < 0 or nxt <= pos or nxt > param_end:
            raise MarkerFileError(
                f"{path}: corrupt parameter section (bad offset at byte {name_end})"
            )
        pos = nxt
    if n_records == 0:
        raise MarkerFileError(f"{path}: corrupt C3D: empty parameter section")
    if data_block < 2 or (data_block - 1) * _BLOCK > size:
        raise MarkerFileError(
            f"{path}: truncated: data section at block {data_block} is outside the file"
        )
    n_frames = max(0, last_frame - first_frame + 1)
    # ezc3d (like most readers) trusts POINT:FRAMES (or LONG_FRAMES) over the
    # 16-bit header words, which some exporters leave stale.
    point_frames = {nm: v for (g, nm), v in frame_params.items() if groups.get(g) == "POINT"}
    if "LONG_FRAMES" in point_frames:
        n_frames = point_frames["LONG_FRAMES"]
    elif "FRAMES" in point_frames:
        n_frames = point_frames["FRAMES"]
    word_bytes = 4 if scale < 0 else 2
    frame_bytes = word_bytes * (4 * n_points + analog_per_frame)
    data_bytes = size - (data_block - 1) * _BLOCK
    available = data_bytes // frame_bytes if frame_bytes else n_frames
    if available < n_frames:
        # Some exporters (NDI Optotrak among them) announce more frames than
        # they write and end cleanly after the last whole frame: ezc3d reads
        # those, and so do we (the report carries a warning). A file that
        # ends inside a frame was cut short.
        remainder = data_bytes - available * frame_bytes
        if remainder != 0:
            raise MarkerFileError(
                f"{path}: truncated: the header announces {n_frames} frames of {n_points} markers "
                f"({n_frames * frame_bytes} data bytes), the file ends after {data_bytes} data "
                f"bytes, inside frame {available + 1}"
            )
    return {
        "n_points": n_points,
        "first_frame": first_frame,
        "n_frames": n_frames,
        "available_frames": min(n_frames, available),
        "rate_hz": rate_hz,
        "analog_per_frame": analog_per_frame,
        "processor": proc_code,
    }


def read_c3d(path: str | Path) -> RawMarkers:
    """Read the 3D points of a C3D file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RawMarkers

    Raises
    ------
    MarkerFileError
        Unreadable, truncated or corrupt file, or no POINT:RATE.
    """
    import ezc3d  # local: the service imports this package without ezc3d

    p = Path(path)
    facts = check_c3d_structure(p)
    warnings: list[str] = []
    try:
        c = ezc3d.c3d(str(p), extract_forceplat_data=False)
    except Exception as exc:  # ezc3d raises bare RuntimeError/IOError on bad files
        raise MarkerFileError(f"{p}: ezc3d cannot read it: {exc}") from None
    params = c["parameters"]
    point = params.get("POINT", {})
    try:
        rate_hz = float(np.ravel(point["RATE"]["value"])[0])
    except (KeyError, IndexError):
        raise MarkerFileError(f"{p}: no POINT:RATE parameter") from None
    labels = [str(s).strip() for s in point.get("LABELS", {}).get("value", [])]
    # Vendors split long label lists over LABELS2, LABELS3...
    for extra in sorted(k for k in point if k.startswith("LABELS") and k != "LABELS"):
        labels += [str(s).strip() for s in point[extra]["value"]]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, n_markers, n_frames)
    n_markers = pts.shape[1]
    if len(labels) < n_markers:
        labels += [f"marker_{i + 1}" for i in range(len(labels), n_markers)]
    labels = labels[:n_markers]
    units_v = point.get("UNITS", {}).get("value", ["mm"])
    units = str(units_v[0]).strip() if len(units_v) else "mm"
    positions = np.ascontiguousarray(np.transpose(pts[:3], (2, 1, 0)))
    if facts["available_frames"] < facts["n_frames"]:
        warnings.append(
            f"the header announces {int(facts['n_frames'])} frames, the file holds "
            f"{int(facts['available_frames'])} whole frames (read those)"
        )
    analog = params.get("ANALOG", {}).get("USED", {}).get("value", [0])
    return RawMarkers(
        path=p,
        format="c3d",
        labels=tuple(labels),
        rate_hz=rate_hz,
        positions=positions,
        units=units or "mm",
        first_frame=int(c["header"]["points"]["first_frame"]) + 1,
        analog_channels=int(np.ravel(analog)[0]) if len(np.ravel(analog)) else 0,
        warnings=tuple(warnings),
    )


def _check_positions(labels: Sequence[str], positions: ArrayLike) -> NDArray[np.float64]:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[1] != len(labels):
        raise ValueError(f"positions must be (n_frames, {len(labels)}, 3), got {pos.shape}")
    if len(set(labels)) != len(labels):
        raise ValueError("labels must be unique")
    return pos


def write_c3d(
    path: str | Path,
    labels: Sequence[str],
    positions: ArrayLike,
    rate_hz: float,
    *,
    units: str = "mm",
) -> None:
    """Write marker trajectories as a float C3D file (atomically).

    Parameters
    ----------
    path : str or Path
    labels : sequence of str, length n_markers
    positions : array_like, shape (n_frames, n_markers, 3)
        Coordinates in ``units``; NaN = missing (stored with residual -1).
    rate_hz : float
    units : str
        ``POINT:UNITS``, default ``"mm"``.
    """
    import ezc3d

    p = Path(path)
    pos = _check_positions(labels, positions)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    pts = np.ones((4, pos.shape[1], pos.shape[0]))
    pts[:3] = np.transpose(pos, (2, 1, 0))
    c["data"]["points"] = pts
    with atomic_path(p, suffix=".c3d") as tmp:
        c.write(str(tmp))


# --------------------------------------------------------------------------- TRC


def write_trc(
    path: str | Path,
    labels: Sequence[str],
    positions: ArrayLike,
    rate_hz: float,
    *,
    units: str = "mm",
) -> None:
    """Write marker trajectories as an OpenSim TRC file (atomically).

    Parameters are as for :func:`write_c3d`. Values are written with 6
    decimals (float32 precision is ~1e-4 mm at 1 m); NaN as empty fields.
    """
    p = Path(path)
    pos = _check_positions(labels, positions)
    n_frames, n_markers = pos.shape[:2]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{p.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate_hz:.6g}\t{rate_hz:.6g}\t{n_frames}\t{n_markers}\t{units}\t{rate_hz:.6g}\t1\t{n_frames}",
        "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n_markers)),
        "",
    ]
    flat = pos.reshape(n_frames, n_markers * 3)
    for f in range(n_frames):
        vals = "\t".join("" if math.isnan(v) else f"{v:.6f}" for v in flat[f].tolist())
        lines.append(f"{f + 1}\t{f / rate_hz:.6f}\t{vals}")
    atomic_write_bytes(p, ("\n".join(lines) + "\n").encode("utf-8"))


def read_trc(path: str | Path) -> RawMarkers:
    """Read an OpenSim TRC file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RawMarkers

    Raises
    ------
    MarkerFileError
        Missing header lines, non-numeric values, or rows of the wrong width.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise MarkerFileError(f"{p}: cannot read TRC: {exc}") from None
    lines = text.splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise MarkerFileError(f"{p}: not a TRC file (no PathFileType header line)")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    meta = {k.strip(): v.strip() for k, v in zip(keys, vals, strict=True)}
    try:
        rate_hz = float(meta.get("DataRate") or meta["CameraRate"])
        n_markers_decl = int(meta["NumMarkers"])
    except (KeyError, ValueError):
        raise MarkerFileError(f"{p}: TRC header lacks DataRate/NumMarkers") from None
    units = meta.get("Units", "mm") or "mm"
    names = [s.strip() for s in lines[3].split("\t")[2:]]
    labels = [s for s in names if s]
    if len(labels) != n_markers_decl:
        raise MarkerFileError(
            f"{p}: TRC header declares {n_markers_decl} markers but names {len(labels)}"
        )
    width = 2 + 3 * len(labels)
    rows: list[list[float]] = []
    first_frame = 1
    for line_no, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = line.split("\t")
        if len(fields) < width:
            fields += [""] * (width - len(fields))
        try:
            if not rows:
                first_frame = int(float(fields[0]))
            rows.append([float(v) if v.strip() else math.nan for v in fields[2:width]])
        except ValueError:
            raise MarkerFileError(f"{p}, line {line_no}: non-numeric value") from None
    positions = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(labels), 3)
    return RawMarkers(
        path=p,
        format="trc",
        labels=tuple(labels),
        rate_hz=rate_hz,
        positions=positions,
        units=units,
        first_frame=first_frame,
    )


def read_marker_file(path: str | Path) -> RawMarkers:
    """Read a ``.c3d`` or ``.trc`` file by its suffix."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".c3d":
        return read_c3d(p)
    if suffix == ".trc":
        return read_trc(p)
    raise MarkerFileError(f"{p}: unknown marker file type {suffix!r} (expected .c3d or .trc)")

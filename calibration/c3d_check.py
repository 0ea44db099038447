"""The framing of a C3D file, checked in pure Python before ezc3d sees it.

Why. ezc3d is a C++ library that trusts the file. One corrupt byte is enough
to take a process down, and a fuzz of one-byte mutants of a synthetic
sentence found how:

* a description length is a signed byte; ezc3d reads a negative one as a
  length near 4 GiB and allocates three buffers of that size (12.6 GB, then
  ``bad_alloc``), or at -1 wraps the size to zero and writes the rest of the
  file into an empty buffer (segfault);
* a group id turned negative makes a parameter read as a group, whose
  "description length" is then the parameter's type byte (-1: segfault);
* an ANALOG:RATE far above POINT:RATE means millions of (empty) analog
  subframes per frame: gigabytes and tens of seconds, or with channels a
  crash;
* a count read from an empty array (``USED`` with a zero dimension) is read
  past the end of that array.

So this module walks the file the way ezc3d reads it and requires every
offset, length and count to agree with the others and with the file size;
a file that fails is a ``MarkerFileError`` naming the file and the field.
It cannot prove ezc3d safe on what passes: the worker process of
:mod:`facestream.calibration.c3d_worker` is the guarantee, this check makes
the usual corruptions a precise message instead of "ezc3d crashed".

The layout (C3D manual, c3d.org). A 512-byte header of 16-bit words (1-based,
as the manual counts): 1 = parameter block and the 0x50 magic byte, 2 = 3D
points, 3 = analog samples per frame (all channels), 4 and 5 = first and last
frame, 7-8 = scale (a float; negative = float data), 9 = first data block,
10 = analog samples per channel per frame, 11-12 = point rate. The parameter
section opens with four bytes (block count in the third, processor type
84/85/86 in the fourth), then records: name length (signed; negative =
locked; 0 ends the section), group id (negative = a group, positive = a
parameter of that group), the name, and a 16-bit offset from that offset
field to the next record (0 = last). A group goes on with a description
length and the description; a parameter with its type (-1 text, 1 byte,
2 int16, 4 float), its number of dimensions (0 = scalar), the dimensions, the
data, a description length and the description. ezc3d requires each record
to end exactly where the offset points; so do we.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from facestream.calibration.marker_types import MarkerFileError

__all__ = ["C3DStructure", "check_c3d_structure", "MAX_POINT_RATE_HZ", "MIN_POINT_RATE_HZ"]

_BLOCK = 512
_PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}
_TYPES = {-1: "text", 1: "byte", 2: "int16", 4: "float"}
_MAX_DIMS = 7  # the C3D manual's limit
# Plausible capture rates. The lower bound also protects the loader: it
# resamples to the model rate, and a rate of 1e-5 Hz would ask for billions
# of frames.
MIN_POINT_RATE_HZ = 1.0
MAX_POINT_RATE_HZ = 100_000.0
# Rotation frames per point frame (ezc3d's ROTATION group; 1 in practice).
MAX_ROTATION_RATIO = 16
# Numeric parameters that ezc3d reads by index 0 (or per channel): each must
# hold at least one number.
_INDEXED = (
    ("POINT", "USED"),
    ("POINT", "SCALE"),
    ("POINT", "RATE"),
    ("POINT", "DATA_START"),
    ("POINT", "FRAMES"),
    ("POINT", "LONG_FRAMES"),
    ("ANALOG", "USED"),
    ("ANALOG", "RATE"),
    ("ANALOG", "GEN_SCALE"),
    ("FORCE_PLATFORM", "USED"),
    ("ROTATION", "USED"),
    ("ROTATION", "DATA_START"),
    ("ROTATION", "RATE"),
    ("ROTATION", "RATIO"),
)


@dataclass(frozen=True)
class C3DStructure:
    """What the check learnt about a C3D file's framing.

    Parameters
    ----------
    n_points : int
        3D points per frame (POINT:USED, equal to header word 2).
    analog_channels : int
        ANALOG:USED.
    analog_per_frame : int
        Analog samples per point frame, all channels together.
    first_frame : int
        Header word 4 (1-based).
    n_frames : int
        Frames announced (POINT:LONG_FRAMES, else POINT:FRAMES, else the header).
    available_frames : int
        Whole frames the data section holds, at most ``n_frames``.
    rate_hz : float
        Point rate, Hz.
    float_data : bool
        Samples are 32-bit floats (negative scale) rather than 16-bit integers.
    processor : str
        ``"intel"`` or ``"dec"``.
    """

    n_points: int
    analog_channels: int
    analog_per_frame: int
    first_frame: int
    n_frames: int
    available_frames: int
    rate_hz: float
    float_data: bool
    processor: str


@dataclass(frozen=True)
class _Param:
    type_code: int
    dims: tuple[int, ...]
    data_at: int  # byte offset of the first element

    @property
    def n_values(self) -> int:
        return math.prod(self.dims) if self.dims else 1


class _Reader:
    """Numbers of one file in its processor's encoding."""

    def __init__(self, path: Path, data: bytes, processor: str) -> None:
        self.path, self.data, self.processor = path, data, processor

    def u16(self, at: int) -> int:
        return int(struct.unpack_from("<H", self.data, at)[0])

    def s8(self, at: int) -> int:
        return int(struct.unpack_from("b", self.data, at)[0])

    def f32(self, at: int) -> float:
        b = self.data[at : at + 4]
        if self.processor == "dec":
            # DEC F-float: the two 16-bit words are swapped relative to IEEE
            # little-endian and the exponent bias is larger by 2 (factor 4).
            if b[0] == 0 and b[1] == 0:
                return 0.0
            return float(struct.unpack("<f", bytes((b[2], b[3], b[0], b[1])))[0]) / 4.0
        return float(struct.unpack("<f", b)[0])

    def values(self, p: _Param) -> list[float]:
        size = abs(p.type_code)
        at = [p.data_at + size * i for i in range(p.n_values)]
        if p.type_code == 4:
            return [self.f32(i) for i in at]
        fmt = "<h" if p.type_code == 2 else "b"  # ezc3d reads both as signed
        return [float(struct.unpack_from(fmt, self.data, i)[0]) for i in at]

    def fail(self, what: str) -> MarkerFileError:
        return MarkerFileError(f"{self.path}: {what}")


def check_c3d_structure(path: Path, data: bytes | None = None) -> C3DStructure:
    """Validate a C3D file's framing before it is handed to ezc3d.

    Parameters
    ----------
    path : Path
        The file (named in error messages).
    data : bytes, optional
        Its content, if already read.

    Returns
    -------
    C3DStructure

    Raises
    ------
    MarkerFileError
        One line naming the file and the field: a wrong magic number or
        processor type, a parameter record that overruns the section or does
        not end where its offset points, a negative length, a count that
        disagrees with the header, an implausible rate, or a data section that
        cannot hold what the header announces.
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
    if _PROCESSORS[proc_code] == "mips":
        raise MarkerFileError(f"{path}: big-endian (MIPS) C3D files are not supported by ezc3d")
    r = _Reader(path, data, _PROCESSORS[proc_code])
    n_param_blocks = max(data[param_start + 2], 1)
    param_end = param_start + n_param_blocks * _BLOCK
    if param_end > size:
        raise r.fail(
            f"truncated: the parameter section needs {n_param_blocks} blocks "
            f"({param_end} bytes), the file has {size}"
        )
    params = _walk_parameters(r, param_start + 4, param_end)
    for key in _INDEXED:
        p = params.get(key)
        if p is None:
            continue
        if p.type_code == -1 or p.n_values == 0:
            raise r.fail(f"corrupt parameter {key[0]}:{key[1]} ({_TYPES[p.type_code]}, "
                         f"{p.n_values} values; a number is needed)")
        if not math.isfinite(r.values(p)[0]):
            raise r.fail(f"corrupt {key[0]}:{key[1]} ({r.values(p)[0]}; a finite number "
                         f"is needed)")

    def number(group: str, name: str) -> float | None:
        p = params.get((group, name))
        return None if p is None else r.values(p)[0]

    # Points: ezc3d takes the count from POINT:USED (0 when absent).
    header_points = r.u16(2)
    n_points = int(number("POINT", "USED") or 0)
    if n_points != header_points:
        raise r.fail(f"corrupt POINT:USED ({n_points}; the header says {header_points} points)")
    header_scale = r.f32(12)
    point_scale = number("POINT", "SCALE")
    if not math.isfinite(header_scale) or header_scale == 0.0:
        raise r.fail(f"corrupt header scale factor ({header_scale:g})")
    same_sign = point_scale is None or (point_scale < 0) == (header_scale < 0)
    if point_scale is not None and not (
        math.isfinite(point_scale) and point_scale != 0.0 and same_sign
    ):
        raise r.fail(f"corrupt POINT:SCALE ({point_scale:g}; the header scale is {header_scale:g})")
    rate_hz = _point_rate(r, number("POINT", "RATE"), r.f32(20))
    # Data start: the header word and POINT:DATA_START must agree, after the
    # parameter section and inside the file.
    data_block = r.u16(16)
    start_param = number("POINT", "DATA_START")
    if start_param is not None and int(start_param) & 0xFFFF != data_block:
        raise r.fail(f"corrupt POINT:DATA_START ({int(start_param)}; the header says block "
                     f"{data_block})")
    if data_block < param_block + n_param_blocks or (data_block - 1) * _BLOCK > size:
        raise r.fail(f"truncated or corrupt: data section at block {data_block} is outside the "
                     f"file or inside the parameter section")
    analog_channels, analog_per_frame = _analog_layout(r, params, rate_hz)
    _check_rotations(r, params, rate_hz)
    first_frame = r.u16(6)
    n_frames = _announced_frames(r, number("POINT", "FRAMES"), number("POINT", "LONG_FRAMES"))
    if n_frames is None:
        last_frame = r.u16(8)
        n_frames = last_frame - first_frame + 1 if first_frame else last_frame + 1
        if n_frames < 0:
            raise r.fail(f"corrupt header: last frame {last_frame} before first frame "
                         f"{first_frame}")
    float_data = header_scale < 0
    frame_bytes = (4 if float_data else 2) * (4 * n_points + analog_per_frame)
    data_bytes = size - (data_block - 1) * _BLOCK
    available = data_bytes // frame_bytes if frame_bytes else n_frames
    if available < n_frames and data_bytes - available * frame_bytes != 0:
        # Some exporters (NDI Optotrak among them) announce more frames than
        # they write and end cleanly after the last whole frame: ezc3d reads
        # those, and so do we (with a warning). A file that ends inside a
        # frame was cut short.
        raise r.fail(
            f"truncated: the header announces {n_frames} frames of {n_points} markers "
            f"({n_frames * frame_bytes} data bytes), the file ends after {data_bytes} data "
            f"bytes, inside frame {available + 1}"
        )
    return C3DStructure(
        n_points=n_points,
        analog_channels=analog_channels,
        analog_per_frame=analog_per_frame,
        first_frame=first_frame,
        n_frames=n_frames,
        available_frames=min(n_frames, available),
        rate_hz=rate_hz,
        float_data=float_data,
        processor=r.processor,
    )


def _walk_parameters(r: _Reader, pos: int, end: int) -> dict[tuple[str, str], _Param]:
    """Walk the records as ezc3d does; return the parameters by (group, name).

    A later record of the same name replaces an earlier one, as in ezc3d.
    """
    data = r.data
    group_names: dict[int, str] = {}
    found: list[tuple[int, str, _Param]] = []
    while True:
        if pos >= end:
            raise r.fail(f"corrupt parameter section (no end marker before byte {end})")
        nchar = r.s8(pos)
        if nchar == 0:
            break
        gid = r.s8(pos + 1)
        name_end = pos + 2 + abs(nchar)
        if gid == 0 or name_end + 3 > end:
            raise r.fail(f"corrupt parameter section (record at byte {pos} "
                         + ("has group id 0)" if gid == 0 else "overruns it)"))
        raw_name = data[pos + 2 : name_end]
        if not all(32 <= c < 127 for c in raw_name):  # names with spaces exist (Qualisys)
            raise r.fail(f"corrupt parameter section (bad name bytes at byte {pos + 2})")
        name = raw_name.decode("ascii")
        offset = r.u16(name_end)
        body = name_end + 2
        if gid < 0:
            what = f"group {name!r}"
            if -gid in group_names or name in group_names.values():
                raise r.fail(f"corrupt parameter section ({what} at byte {pos} defined twice)")
            group_names[-gid] = name
            desc_at = body
        else:
            type_code, ndims = r.s8(body), r.s8(body + 1)
            what = f"parameter {name!r}"
            if type_code not in _TYPES or not 0 <= ndims <= _MAX_DIMS or (
                type_code == -1 and ndims == 0
            ):
                raise r.fail(f"corrupt {what} at byte {pos} (type {type_code}, {ndims} dims)")
            if body + 2 + ndims > end:
                raise r.fail(f"corrupt {what} at byte {pos} (overruns the parameter section)")
            p = _Param(type_code, tuple(data[body + 2 : body + 2 + ndims]), body + 2 + ndims)
            desc_at = p.data_at + abs(type_code) * p.n_values
            found.append((gid, name, p))
        if desc_at + 1 > end:
            raise r.fail(f"corrupt {what} at byte {pos} (data overruns the parameter section)")
        desc_len = r.s8(desc_at)
        record_end = desc_at + 1 + desc_len
        if desc_len < 0 or record_end > end:
            raise r.fail(f"corrupt {what} at byte {pos} (description length {desc_len})")
        if offset == 0:
            break
        if name_end + offset != record_end:
            raise r.fail(f"corrupt {what} at byte {pos} (ends at byte {record_end}, its offset "
                         f"points to byte {name_end + offset})")
        pos = record_end
    return {(group_names.get(g, ""), n): p for g, n, p in found}


def _point_rate(r: _Reader, param: float | None, header: float) -> float:
    # ezc3d takes POINT:RATE, or the header's rate when the parameter is 0.
    rate = param if param else header
    if not MIN_POINT_RATE_HZ <= rate <= MAX_POINT_RATE_HZ:  # NaN fails too
        field = "POINT:RATE" if param else "header point rate"
        raise r.fail(f"corrupt {field} ({rate:g} Hz; expected {MIN_POINT_RATE_HZ:g} to "
                     f"{MAX_POINT_RATE_HZ:g} Hz)")
    return rate


def _analog_layout(
    r: _Reader, params: Mapping[tuple[str, str], _Param], rate_hz: float
) -> tuple[int, int]:
    """(channels, samples per point frame), as ezc3d will lay them out."""

    def number(name: str) -> float | None:
        p = params.get(("ANALOG", name))
        return None if p is None else r.values(p)[0]

    channels = int(number("USED") or 0)
    analog_rate = number("RATE") or 0.0
    header_per_frame, header_per_channel = r.u16(4), r.u16(18)  # header words 3 and 10
    if channels < 0:
        raise r.fail(f"corrupt ANALOG:USED ({channels})")
    if not (math.isfinite(analog_rate) and 0.0 <= analog_rate <= 1e3 * MAX_POINT_RATE_HZ):
        raise r.fail(f"corrupt ANALOG:RATE ({analog_rate:g} Hz)")
    # ezc3d makes int(ANALOG:RATE / POINT:RATE) analog subframes per frame
    # whatever the header says, even with no channels.
    subframes = int(analog_rate / rate_hz)
    if channels == 0:
        if header_per_frame != 0:
            raise r.fail(f"corrupt header: {header_per_frame} analog samples per frame, "
                         f"ANALOG:USED is 0")
        if subframes > max(header_per_channel, 1):
            raise r.fail(f"corrupt ANALOG:RATE ({analog_rate:g} Hz, {subframes} samples per "
                         f"frame; the header says {header_per_channel})")
        return 0, 0
    if subframes < 1 or subframes != header_per_channel or channels * subframes != header_per_frame:
        raise r.fail(
            f"corrupt ANALOG:USED or ANALOG:RATE ({channels} channels at {analog_rate:g} Hz, "
            f"{subframes} samples per frame each; the header says {header_per_frame} samples "
            f"per frame, {header_per_channel} per channel)"
        )
    for name in ("SCALE", "OFFSET"):
        # Vendors continue long arrays in SCALE2, SCALE3...; ezc3d reads one per channel.
        parts = (name, *(f"{name}{i}" for i in range(2, 100)))
        n = sum(p.n_values for (g, k), p in params.items() if g == "ANALOG" and k in parts)
        if n < channels:
            raise r.fail(f"corrupt ANALOG:{name} ({n} values for {channels} channels)")
    return channels, channels * subframes


def _check_rotations(r: _Reader, params: Mapping[tuple[str, str], _Param], rate_hz: float) -> None:
    """ROTATION (ezc3d's extension): ezc3d makes frames x ratio rotation frames."""
    keys = ("RATIO", "RATE", "USED", "DATA_START")  # numbers, checked non-empty above
    values = {k: r.values(params[("ROTATION", k)])[0] for k in keys if ("ROTATION", k) in params}
    ratio = values["RATIO"] if "RATIO" in values else values.get("RATE", 0.0) / rate_hz
    if not 0.0 <= ratio <= MAX_ROTATION_RATIO:  # NaN fails too
        raise r.fail(f"corrupt ROTATION:RATIO or ROTATION:RATE (ratio {ratio:g} to the point "
                     f"rate; expected 0 to {MAX_ROTATION_RATIO})")
    used, start = values.get("USED", 0.0), values.get("DATA_START", 1.0)
    if used < 0 or (used > 0 and not 1 <= start <= len(r.data) // _BLOCK + 1):
        raise r.fail(f"corrupt ROTATION:USED or ROTATION:DATA_START ({used:g} rotations from "
                     f"block {start:g})")


def _announced_frames(r: _Reader, frames: float | None, long_frames: float | None) -> int | None:
    """Frames announced by the parameters (None: take the header's words)."""
    if long_frames is not None:
        if not (math.isfinite(long_frames) and 0 <= long_frames < 2**31
                and long_frames == int(long_frames)):
            raise r.fail(f"corrupt POINT:LONG_FRAMES ({long_frames})")
        return int(long_frames)
    if frames is not None and not math.isfinite(frames):
        raise r.fail(f"corrupt POINT:FRAMES ({frames})")
    if frames:
        # A 16-bit count; ezc3d reads a negative one as unsigned (65535 for -1,
        # which writers use for "see LONG_FRAMES").
        return int(frames) & 0xFFFF
    return None

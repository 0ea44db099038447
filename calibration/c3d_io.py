"""Marker files on disk: C3D (through ezc3d) and TRC (OpenSim's text format).

This module reads and writes *raw* marker tables, in the file's own labels,
units and rate; matching to a layout, unit conversion, resampling and gap
filling live in ``facestream.calibration.recordings``.

C3D safety. ezc3d is a C++ library, and one corrupt byte can make it crash,
allocate gigabytes or hang. Two defences stand between it and the caller
(``docs/loading.md``, "Corrupt files"):

1. :func:`~facestream.calibration.c3d_check.check_c3d_structure` walks the
   header and the parameter section in pure Python, the way ezc3d reads
   them, and requires every offset, length, count and rate to agree with the
   others and with the file size. A file that fails is a ``MarkerFileError``
   naming the file and the field, and ezc3d never sees it.
2. ezc3d itself runs in a worker process
   (:mod:`facestream.calibration.c3d_worker`) with a memory cap and a time
   limit, so a crash, a blow-up or a hang in what got past the check is a
   ``MarkerFileError`` too, and the next file still loads.

:func:`read_c3d_many` is the one C3D read path (:func:`read_c3d` is a batch
of one). Writing stays in-process: we write what we trust.

Missing samples. C3D marks an occluded marker by a negative residual; ezc3d
gives NaN coordinates for those, and so do we. TRC leaves the fields empty;
we read those (and literal ``NaN``) as NaN and write NaN as empty fields.

Writes are atomic: the file is written to a temporary name in the same
folder and moved over the target with ``os.replace``, so a crash never leaves
a half-written file under the final name.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from facestream.calibration.atomic_file import atomic_path, atomic_write_bytes
from facestream.calibration.c3d_check import C3DStructure, check_c3d_structure
from facestream.calibration.marker_types import MarkerFileError, RawMarkers, RecordingError
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MarkerFileError",
    "RecordingError",
    "RawMarkers",
    "read_marker_file",
    "read_c3d",
    "read_c3d_many",
    "read_trc",
    "write_c3d",
    "write_trc",
    "check_c3d_structure",
    "atomic_write_bytes",
]


def read_c3d_many(paths: Sequence[str | Path]) -> list[RawMarkers | MarkerFileError]:
    """Read the 3D points of C3D files, each checked and then parsed in a worker process.

    The batch path of the C3D reader: :func:`read_c3d` is a batch of one.
    Files are read in the shared worker pool
    (:func:`facestream.calibration.c3d_worker.shared_pool`), several at once.

    Parameters
    ----------
    paths : sequence of str or Path

    Returns
    -------
    list
        Per file, in order: its ``RawMarkers``, or the ``MarkerFileError``
        (one line naming the file) that says why it cannot be read. A bad
        file never stops the others.
    """
    from facestream.calibration.c3d_worker import shared_pool  # starts processes: on demand

    files = [Path(p) for p in paths]
    out: dict[int, RawMarkers | MarkerFileError] = {}
    checked: dict[int, C3DStructure] = {}
    for i, p in enumerate(files):
        try:
            checked[i] = check_c3d_structure(p)
        except MarkerFileError as exc:
            out[i] = exc
    order = sorted(checked)
    raws = shared_pool().read([files[i] for i in order]) if order else []
    for i, raw in zip(order, raws, strict=True):
        out[i] = raw if isinstance(raw, MarkerFileError) else _with_warnings(raw, checked[i])
    return [out[i] for i in range(len(files))]


def _with_warnings(raw: RawMarkers, facts: C3DStructure) -> RawMarkers:
    if facts.available_frames >= facts.n_frames:
        return raw
    note = (
        f"the header announces {facts.n_frames} frames, the file holds "
        f"{facts.available_frames} whole frames (read those)"
    )
    return replace(raw, warnings=(*raw.warnings, note))


def read_c3d(path: str | Path) -> RawMarkers:
    """Read the 3D points of a C3D file (checked, then parsed in a worker process).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RawMarkers

    Raises
    ------
    MarkerFileError
        Unreadable, truncated or corrupt file, no POINT:RATE, or ezc3d
        crashed, ran out of memory or time on it.
    """
    (raw,) = read_c3d_many([path])
    if isinstance(raw, MarkerFileError):
        raise raw
    return raw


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
        Coordinates in ``units``; NaN = missing (stored as residual -1 with
        zero coordinates, the C3D convention; valid samples get residual 0).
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
    missing: NDArray[np.bool_] = ~np.all(np.isfinite(pos), axis=2)  # (n_frames, n_markers)
    pts = np.ones((4, pos.shape[1], pos.shape[0]))
    # C3D's convention for a missing sample: residual -1 (and zero
    # coordinates), so that every reader, not only ezc3d, skips it.
    pts[:3] = np.transpose(np.where(missing[..., None], 0.0, pos), (2, 1, 0))
    c["data"]["points"] = pts
    residuals = np.where(missing.T, -1.0, 0.0)[None]  # (1, n_markers, n_frames)
    c["data"]["meta_points"] = {
        "residuals": residuals,
        "camera_masks": np.zeros((7, pos.shape[1], pos.shape[0]), dtype=bool),
    }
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

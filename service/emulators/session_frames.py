"""What an emulated device plays: labelled marker trajectories from a session or a log.

A real mocap system streams its own labels and lab coordinates, so a session
folder is played as recorded (:func:`frames_of_session`: the raw labels of
the first sentence file, every sentence in order, converted to mm, never
head-aligned or resampled). A replay log holds layout ids, which are played
under the layout's names (:func:`frames_of_log`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import RecordingError, read_marker_file
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.recordings import UNIT_SCALE_TO_MM, sentence_files
from facestream.protocol.batch import decode_datagrams
from facestream.protocol.stream import CorruptFrame, StreamDecoder
from facestream.service.logfile import read_replay
from numpy.typing import NDArray

__all__ = ["EmulatedTake", "frames_of_log", "frames_of_session", "label_columns"]


@dataclass(frozen=True)
class EmulatedTake:
    """Labelled frames at a fixed rate.

    Parameters
    ----------
    labels : tuple of str, length m
        The device's marker labels.
    positions_mm : ndarray, shape (n_frames, m, 3), float32
        Lab coordinates in mm, NaN = missing.
    rate_hz : float
        Capture rate.
    """

    labels: tuple[str, ...]
    positions_mm: NDArray[np.float32]
    rate_hz: float

    @property
    def n_frames(self) -> int:
        return int(self.positions_mm.shape[0])


def frames_of_session(folder: str | Path) -> EmulatedTake:
    """Every sentence file of a session folder (or one file), as recorded.

    Raises
    ------
    RecordingError
        No marker files, unknown units, or sentences whose labels or rates differ.
    """
    p = Path(folder)
    files = sentence_files(p) if p.is_dir() else [p]
    if not files:
        raise RecordingError(f"{p}: no .c3d or .trc files in this folder")
    parts: list[NDArray[np.float32]] = []
    labels: tuple[str, ...] = ()
    rate_hz = 0.0
    for f in files:
        raw = read_marker_file(f)
        scale = UNIT_SCALE_TO_MM.get(raw.units.strip().lower())
        if scale is None:
            raise RecordingError(f"{f}: unknown units {raw.units!r} (expected mm, cm or m)")
        if not labels:
            labels, rate_hz = tuple(raw.labels), float(raw.rate_hz)
        elif tuple(raw.labels) != labels or float(raw.rate_hz) != rate_hz:
            raise RecordingError(
                f"{f}: labels or rate differ from {files[0].name}; a device streams one label set"
            )
        parts.append((raw.positions * scale).astype(np.float32))
    return EmulatedTake(labels, np.concatenate(parts), rate_hz)


def frames_of_log(
    path: str | Path, *, layout: Layout | None = None, rate_hz: float = 120.0
) -> EmulatedTake:
    """The frames of a replay log, labelled with the layout's names (NaN where absent).

    Raises
    ------
    LogFileError
        Not a replay log.
    RecordingError
        No decodable frame, or an id the layout lacks.
    """
    layout = layout or default_layout()
    replay = read_replay(path)
    payloads = [payload for _, payload in replay.records]
    if replay.kind == "serial":
        items = list(StreamDecoder().decode_chunks(payloads))
    else:
        items = list(decode_datagrams(payloads))
    runs = [item for item in items if not isinstance(item, CorruptFrame)]
    if not runs:
        raise RecordingError(f"{path}: no marker frames to play")
    ids: list[int] = []
    for run in runs:
        ids += [i for i in run.marker_ids if i not in ids]
    unknown = [i for i in ids if i not in layout.ids]
    if unknown:
        raise RecordingError(f"{path}: marker ids {unknown} are not in layout {layout.name!r}")
    col = {mid: j for j, mid in enumerate(ids)}
    chunks: list[NDArray[np.float32]] = []
    for run in runs:
        block = np.full((run.frame_numbers.shape[0], len(ids), 3), np.nan, dtype=np.float32)
        block[:, [col[i] for i in run.marker_ids]] = run.positions_mm
        chunks.append(block)
    labels = tuple(layout.names[layout.ids.index(i)] for i in ids)
    return EmulatedTake(labels, np.concatenate(chunks), rate_hz)


def label_columns(labels: list[str], label: str) -> list[int]:
    """The columns of ``label`` ("" = none), for a fault that names a marker.

    Raises
    ------
    ValueError
        A label the take does not have.
    """
    columns = [j for j, lab in enumerate(labels) if lab == label]
    if label and not columns:
        raise ValueError(f"--occlude {label!r}: no such label in the take")
    return columns

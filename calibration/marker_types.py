"""What a marker file reader returns and raises, shared by the readers and the C3D worker.

``RawMarkers`` is a plain record of numpy arrays and strings, so that a worker
process can build it and send it back by pickling. ``RecordingError`` and
``MarkerFileError`` are the loader's one error family; every message names the
file. All three are importable from ``facestream.calibration.c3d_io`` (and the
errors from ``facestream.calibration.recordings``), which is where callers
should take them from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["RecordingError", "MarkerFileError", "RawMarkers"]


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

"""Four articulatory features of the mouth, in mm, from all-marker positions.

Experiment software often wants a handful of numbers rather than 57 markers.
These are the classic speech-kinematics measures (``docs/protocol.md``
section 3.3 is normative), computed from the reconstructed marker positions
in head coordinates (x to the subject's left, y up, z forward):

================ ==================================================== =======
lip_aperture     | LIP_UC - LIP_LCN |   (upper to lower lip centre)    mm
lip_width        | LIP_LC - LIP_RC  |   (left to right lip corner)     mm
jaw_opening      | NBR - CHIN_C | minus its value at rest             mm
lip_protrusion   mean z displacement from rest of LIP_UC and LIP_LCN  mm,
                 forward (+z, out of the face) positive
================ ==================================================== =======

Markers are found by *name*, so any layout with these six names works (in
the default face57 layout they are ids 36, 40, 34, 38, 12 and 55); a layout
without one of them is refused when the extractor is built, not on the first
frame. NaN propagates: a feature whose markers are missing is NaN.

The extractor precomputes the flat indices of the 18 coordinates it needs,
so the per-frame call gathers them once and allocates only its (4,) result
(nothing more than a short list, given ``out``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError

__all__ = ["FEATURE_MARKERS", "FEATURE_NAMES", "FeatureExtractor", "LayoutLike"]

_dist = math.dist

FEATURE_NAMES = ("lip_aperture", "lip_width", "jaw_opening", "lip_protrusion")
"""Order of the four values in every feature vector (and in ``/face/features``)."""
FEATURE_MARKERS = ("LIP_UC", "LIP_LC", "NBR", "LIP_LCN", "LIP_RC", "CHIN_C")
"""Marker names the features need; the order pairs row i with row i + 3."""


class LayoutLike(Protocol):
    """Anything with marker names and rest positions (e.g. a calibration Layout)."""

    @property
    def names(self) -> tuple[str, ...]: ...

    @property
    def rest_positions_mm(self) -> NDArray[np.float64]: ...


class FeatureExtractor:
    """Compute the four features from full-layout marker positions.

    Parameters
    ----------
    marker_names : sequence of str, length n_markers
        Marker names in layout order.
    rest_positions_mm : array_like, shape (n_markers, 3)
        Rest pose in head coordinates, mm (jaw opening and protrusion are
        relative to it).

    Raises
    ------
    LocalProtocolError
        If a required marker name is missing or the rest pose has the wrong
        shape or non-finite values at the required markers.

    Examples
    --------
    >>> names = ["LIP_UC", "LIP_LC", "NBR", "LIP_LCN", "LIP_RC", "CHIN_C"]
    >>> rest = np.array([[0, -56, 103], [25, -62, 95], [0, 2, 103],
    ...                  [0, -68, 101], [-25, -62, 95], [0, -104, 89]], float)
    >>> FeatureExtractor(names, rest).compute(rest).round(2).tolist()
    [12.17, 50.0, 0.0, 0.0]
    """

    def __init__(self, marker_names: Sequence[str], rest_positions_mm: ArrayLike) -> None:
        names = list(marker_names)
        missing = [m for m in FEATURE_MARKERS if m not in names]
        if missing:
            raise LocalProtocolError(
                f"layout lacks marker(s) {', '.join(missing)} needed for the OSC features "
                f"({', '.join(FEATURE_NAMES)})"
            )
        rest = np.asarray(rest_positions_mm, dtype=np.float64)
        if rest.shape != (len(names), 3):
            raise LocalProtocolError(
                f"rest_positions_mm has shape {rest.shape}, expected ({len(names)}, 3)"
            )
        self.marker_names = tuple(names)
        self.indices = np.array([names.index(m) for m in FEATURE_MARKERS], dtype=np.intp)
        rest_sel = rest[self.indices]
        if not np.all(np.isfinite(rest_sel)):
            raise LocalProtocolError("rest positions of the feature markers must be finite")
        self.rest_jaw_mm = float(np.linalg.norm(rest_sel[2] - rest_sel[5]))
        self.rest_lip_z_mm = float((rest_sel[0, 2] + rest_sel[3, 2]) / 2.0)
        self._flat_indices = (self.indices[:, None] * 3 + np.arange(3)).ravel()

    @classmethod
    def from_layout(cls, layout: LayoutLike) -> FeatureExtractor:
        """Build from a layout object (its names and rest positions)."""
        return cls(layout.names, layout.rest_positions_mm)

    def compute(
        self, positions_mm: NDArray[np.float64], out: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """Features of one frame.

        Parameters
        ----------
        positions_mm : ndarray, shape (n_markers, 3)
            All markers, layout order, head coordinates, mm.
        out : ndarray, shape (4,), optional
            Where to write the result.

        Returns
        -------
        ndarray, shape (4,)
            lip_aperture, lip_width, jaw_opening, lip_protrusion, mm.
        """
        if out is None:
            out = np.empty(4)
        # One gather of the 18 needed coordinates into a Python list, then
        # scalar math: about 4x faster than a chain of tiny numpy ufunc calls.
        v = positions_mm.take(self._flat_indices).tolist()
        out[0] = _dist(v[0:3], v[9:12])
        out[1] = _dist(v[3:6], v[12:15])
        out[2] = _dist(v[6:9], v[15:18]) - self.rest_jaw_mm
        out[3] = (v[2] + v[11]) * 0.5 - self.rest_lip_z_mm
        return out

    def compute_many(self, positions_mm: ArrayLike) -> NDArray[np.float64]:
        """Features of many frames.

        Parameters
        ----------
        positions_mm : array_like, shape (n_frames, n_markers, 3)

        Returns
        -------
        ndarray, shape (n_frames, 4)
        """
        pos = np.asarray(positions_mm, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[1:] != (len(self.marker_names), 3):
            raise LocalProtocolError(
                f"positions_mm has shape {pos.shape}, expected (n_frames, "
                f"{len(self.marker_names)}, 3)"
            )
        if pos.shape[0] == 1:  # a live frame: the scalar kernel is 3x faster than ufuncs
            return self.compute(pos[0])[None]
        sel = pos[:, self.indices]
        dist = np.linalg.norm(sel[:, :3] - sel[:, 3:], axis=2)
        result = np.empty((pos.shape[0], 4))
        result[:, :3] = dist
        result[:, 2] -= self.rest_jaw_mm
        result[:, 3] = (sel[:, 0, 2] + sel[:, 3, 2]) * 0.5 - self.rest_lip_z_mm
        return result

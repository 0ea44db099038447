"""Is a frame of markers in mm? A face's span tells metres, mm and the wrong unit apart.

Motion-capture systems stream metres (Motive, LSL outlets) or mm (QTM, C3D
files), and a wrong unit setting is the commonest way a live connection
gives garbage. A face's markers span 100 to 300 mm, so the span of one
frame tells the two apart long before anything else would: every source
(QTM, NatNet, XDF) checks its first complete frame with :func:`unit_warning`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FACE_SPAN_MM", "unit_warning"]

FACE_SPAN_MM = (2.0, 5000.0)
"""What a face's markers can span, mm: outside it the unit is wrong."""


def unit_warning(xyz_mm: np.ndarray) -> str:
    """A warning when a frame's markers span less or more than a face could: the wrong unit.

    A face's markers span 100 to 300 mm; the same positions in metres read
    as mm span 0.1 to 0.3, and mm read as metres (Motive set to mm) span
    100 to 300 m. Under 2 mm or over 5 m across the finite markers means the
    unit is wrong.
    """
    finite = xyz_mm[np.isfinite(xyz_mm).all(axis=1)]
    if finite.shape[0] < 3:
        return ""
    span = float(np.max(finite.max(axis=0) - finite.min(axis=0)))
    low, high = FACE_SPAN_MM
    if span < low:
        return (f"the markers span only {span:.3g} mm: the system seems to stream metres, "
                "not mm (set its unit to mm); the reconstruction will be wrong")
    if span > high:
        return (f"the markers span {span:.3g} mm, more than a face could: the system seems "
                "to stream mm where metres are expected (set its unit to metres); the "
                "reconstruction will be wrong")
    return ""

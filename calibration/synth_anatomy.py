"""The synthetic talker's anatomy: rest pose, lip line, head-fixed markers, sources.

:func:`make_talker` fixes everything about one synthetic talker that does
not change from sentence to sentence, from the master seed alone: the rest
pose (layout positions plus a fixed perturbation), which markers lie on or
above / on or below the lip line, which are head-fixed (forehead, temples,
nose bridge; they get no facial motion), and the fourteen sources of
:mod:`facestream.calibration.synth_sources` with their jittered centres and
gains. :class:`Talker` holds it and turns source activations into marker
displacements (:meth:`Talker.displacements_mm`), soft-tissue lag and the
jaw's true rotation included.

:func:`critically_damped` is the second-order filter of the model: here it
lags the tissue far from a source's centre, in
:mod:`facestream.calibration.synth_sentences` it smooths articulator targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.synth_sources import (
    CONDYLE_YZ_MM,
    TISSUE_LAG_HZ,
    Source,
    field_sources,
    jaw_source,
)
from numpy.typing import NDArray
from scipy.signal import lfilter

__all__ = [
    "HEAD_FIXED_NAMES",
    "LIP_LINE_TOL_MM",
    "LIP_LINE_Y_MM",
    "RATE_HZ",
    "Talker",
    "critically_damped",
    "make_talker",
]

RATE_HZ = 120.0
HEAD_FIXED_NAMES = ("FH_R", "FH_C", "FH_L", "TMP_R", "TMP_L", "NBR")

# Lip line at the height of the lip corners; markers within this distance of
# it (the corners) are shared by the upper and lower lip.
LIP_LINE_Y_MM = -62.0
LIP_LINE_TOL_MM = 2.0
# Head-fixed markers are recognised by name in the layout, or, for other
# layouts, as markers above this height (forehead) are treated as rigid.
_FOREHEAD_Y_MM = 45.0


@dataclass(frozen=True, eq=False)
class Talker:
    """The anatomy shared by all sessions of one synthetic talker.

    Parameters
    ----------
    layout : Layout
    rest_positions_mm : ndarray, shape (n_markers, 3)
        This talker's rest pose (layout positions plus a fixed anatomical
        perturbation), head coordinates.
    sources : tuple of Source
    upper_mask, lower_mask : ndarray of bool, shape (n_markers,)
        Markers on or above / on or below the lip line.
    head_fixed : ndarray of bool, shape (n_markers,)
    seed : int
    """

    layout: Layout
    rest_positions_mm: NDArray[np.float64]
    sources: tuple[Source, ...]
    upper_mask: NDArray[np.bool_]
    lower_mask: NDArray[np.bool_]
    head_fixed: NDArray[np.bool_]
    seed: int

    @property
    def source_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sources)

    def source(self, name: str) -> Source:
        for s in self.sources:
            if s.name == name:
                return s
        raise KeyError(name)

    def displacements_mm(self, activations: NDArray[np.float64]) -> NDArray[np.float64]:
        """Marker displacements from rest for given source activations.

        Parameters
        ----------
        activations : ndarray, shape (n_frames, n_sources)
            In source order; the jaw column in degrees.

        Returns
        -------
        ndarray, shape (n_frames, n_markers, 3), mm
        """
        act = np.asarray(activations, dtype=np.float64)
        n = self.layout.n_markers
        disp = np.zeros((act.shape[0], n, 3))
        lin = [i for i, s in enumerate(self.sources) if s.kind == "field"]
        if lin:
            a = act[:, lin]
            a_lp = critically_damped(a, np.full(len(lin), TISSUE_LAG_HZ), RATE_HZ)
            fields = np.stack([self.sources[i].field_mm for i in lin])  # (S, n, 3)
            lag = np.stack([self.sources[i].lag for i in lin])  # (S, n)
            disp += np.einsum("ts,snk->tnk", a, fields * (1.0 - lag)[..., None])
            disp += np.einsum("ts,snk->tnk", a_lp, fields * lag[..., None])
        for i, s in enumerate(self.sources):
            if s.kind != "rotation":
                continue
            # Each marker turns by its own fraction of the jaw angle about the
            # condyle axis: a true rotation, so the motion is not linear.
            phi = np.deg2rad(act[:, i])[:, None] * s.weights[None, :]  # (T, n)
            y0, z0 = CONDYLE_YZ_MM
            dy = self.rest_positions_mm[:, 1] - y0
            dz = self.rest_positions_mm[:, 2] - z0
            c, sn = np.cos(phi), np.sin(phi)
            disp[:, :, 1] += dy * c - dz * sn - dy
            disp[:, :, 2] += dy * sn + dz * c - dz
        return disp


def critically_damped(
    x: NDArray[np.float64], freq_hz: NDArray[np.float64], rate_hz: float
) -> NDArray[np.float64]:
    """Filter step targets (T, S) through 2nd-order critically damped systems."""
    out = np.empty_like(x)
    for j in range(x.shape[1]):
        a = math.exp(-2.0 * math.pi * float(freq_hz[j]) / rate_hz)
        # Start from the first target, so a rest segment stays exactly still.
        zi = np.array([a * x[0, j]])
        y1, _ = lfilter([1.0 - a], [1.0, -a], x[:, j], zi=zi)
        y2, _ = lfilter([1.0 - a], [1.0, -a], y1, zi=zi)
        out[:, j] = y2
    return out


def make_talker(layout: Layout | None = None, *, seed: int = 0) -> Talker:
    """Build the anatomy of a synthetic talker.

    Parameters
    ----------
    layout : Layout, optional
        Marker layout in head coordinates; default ``face57``. Fields are
        placed by geometry, so any facial layout in the same head frame works.
    seed : int
        Master seed. The anatomy (rest perturbation of 0.7 mm RMS, field
        centres jittered by 1.5 mm, gains by ±10 %) depends only on it.

    Returns
    -------
    Talker

    Examples
    --------
    >>> t = make_talker(seed=0)
    >>> len(t.sources), t.layout.n_markers
    (14, 57)
    """
    layout = layout or default_layout()
    rng = np.random.default_rng([seed, 0])
    n = layout.n_markers
    base = layout.rest_positions_mm
    head_fixed = np.array([nm in HEAD_FIXED_NAMES for nm in layout.names])
    if not head_fixed.any():
        head_fixed = base[:, 1] > _FOREHEAD_Y_MM
    rest = base + rng.normal(0.0, 0.7 / math.sqrt(3.0), size=(n, 3))
    y = base[:, 1]
    upper = y >= LIP_LINE_Y_MM - LIP_LINE_TOL_MM
    lower = y <= LIP_LINE_Y_MM + LIP_LINE_TOL_MM
    movable = ~head_fixed

    sources = [jaw_source(rng, base, rest, lower, movable)]
    sources += field_sources(rng, base, upper, lower, movable)
    for s in sources:
        s.weights.setflags(write=False)
        s.field_mm.setflags(write=False)
        s.lag.setflags(write=False)
    return Talker(layout, rest, tuple(sources), upper, lower, head_fixed, seed)

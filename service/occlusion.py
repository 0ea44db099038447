"""Least-squares fill of occluded selected markers from the observed ones.

The region model says nothing about how the selected markers co-vary (they
are, by construction, the independent ones), so the fill uses a prior
covariance Σ (k × k, one scalar per pair, like the model's own coefficients,
shared by x, y and z). With observed set o and missing set m, the
least-squares (kriging / Gaussian conditional mean) estimate is
``disp_m = Σ_mo (Σ_oo + λI)⁻¹ disp_o``.

Σ comes from the model's metrics (``metrics["selected_covariance"]``, k × k,
when calibration stored one) or otherwise from a squared-exponential kernel
on the selected markers' rest positions, length scale twice the median
nearest-neighbour distance: near neighbours move together, far markers
contribute little. The gain ``Σ_mo (Σ_oo + λI)⁻¹`` depends only on the
occlusion pattern, so it is solved once per pattern and cached (bounded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from numpy.typing import NDArray

__all__ = ["FillGain", "OcclusionFill"]

_RIDGE = 1e-6  # relative ridge on Σ_oo: keeps the per-pattern solve well posed
_MAX_PATTERNS = 1024  # up to 2^k occlusion patterns: bound the cache

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]


@dataclass(frozen=True, slots=True)
class FillGain:
    """The fill of one occlusion pattern: ``disp[missing] = gain @ disp[observed]``."""

    observed: IndexArray
    missing: IndexArray
    gain: FloatArray  # (m, o)


class OcclusionFill:
    """Per-pattern least-squares gains for filling occluded selected markers.

    Parameters
    ----------
    model : RegionModelFile
        Supplies ``selected_covariance`` (metrics) or the rest positions.
    min_observed : int
        Fewest observed selected markers a frame may have to be filled;
        below it :meth:`gain_for` returns None (the frame is held).
    covariance : ndarray, shape (k, k), optional
        An explicit prior covariance of the selected displacements.
    """

    def __init__(
        self,
        model: RegionModelFile,
        *,
        min_observed: int,
        covariance: FloatArray | None = None,
    ) -> None:
        self.k = model.k
        self.min_observed = min_observed
        self.covariance = self._prior(model, covariance)
        self._cache: dict[bytes, FillGain | None] = {}

    def _prior(self, model: RegionModelFile, explicit: FloatArray | None) -> FloatArray:
        k = self.k
        cov = explicit
        if cov is None:
            stored = model.metrics.get("selected_covariance")
            if stored is not None and np.shape(stored) == (k, k):
                cov = np.asarray(stored, dtype=np.float64)
        if cov is None:
            pts = model.rest_positions_mm[list(model.selected_indices)]
            d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
            if k > 1:
                nn = np.sqrt(np.where(np.eye(k, dtype=bool), np.inf, d2).min(axis=1))
                length_mm = max(2.0 * float(np.median(nn)), 1e-3)
            else:
                length_mm = 1.0
            cov = np.exp(-d2 / (2.0 * length_mm**2))
        cov = np.asarray(cov, dtype=np.float64)
        if cov.shape != (k, k):
            raise ValueError(f"fill covariance has shape {cov.shape}, expected ({k}, {k})")
        if not np.isfinite(cov).all():
            raise ValueError("fill covariance holds NaN or inf")
        return cov

    def gain_for(self, missing_mask: NDArray[np.bool_]) -> FillGain | None:
        """The fill for one occlusion pattern (k,) bool, True = missing; None = hold."""
        key = missing_mask.tobytes()
        try:
            return self._cache[key]
        except KeyError:
            pass
        miss = np.flatnonzero(missing_mask)
        obs = np.flatnonzero(~missing_mask)
        entry: FillGain | None
        if obs.size < self.min_observed:
            entry = None
        else:
            cov = self.covariance
            s_oo = cov[np.ix_(obs, obs)]
            ridge = _RIDGE * max(float(np.trace(s_oo)) / obs.size, 1e-12)
            s_mo = cov[np.ix_(miss, obs)]
            gain = np.linalg.solve(s_oo + ridge * np.eye(obs.size), s_mo.T).T  # (m, o)
            entry = FillGain(obs, miss, np.ascontiguousarray(gain))
        if len(self._cache) >= _MAX_PATTERNS:
            self._cache.clear()
        self._cache[key] = entry
        return entry

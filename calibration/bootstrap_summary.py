"""The bootstrap's summaries: one figure's spread, and every method's draws.

Split from :mod:`facestream.calibration.bootstrap` (which re-exports both);
nothing here runs a selector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from facestream.calibration.matrix import CalibrationError
from numpy.typing import NDArray

__all__ = ["BootstrapComparison", "Spread"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Spread:
    """One figure's bootstrap distribution, summarised.

    Parameters
    ----------
    mean, sd : float
        Mean and standard deviation over the resamples (sd: the standard
        error of the figure).
    low, median, high : float
        Percentiles: ``low`` and ``high`` bound the central ``level``
        interval.
    level : float
    n : int
        Resamples.
    """

    mean: float
    sd: float
    low: float
    median: float
    high: float
    level: float
    n: int

    @classmethod
    def of(cls, values: FloatArray, level: float = 0.95) -> Spread:
        v = np.asarray(values, dtype=np.float64)
        if v.size == 0:
            raise CalibrationError("no resamples to summarise")
        tail = 0.5 * (1.0 - level)
        lo, med, hi = np.quantile(v, [tail, 0.5, 1.0 - tail])
        sd = float(v.std(ddof=1)) if v.size > 1 else 0.0
        return cls(float(v.mean()), sd, float(lo), float(med), float(hi), float(level), v.size)

    @property
    def holds_zero(self) -> bool:
        """The interval holds 0: as a difference, within the noise."""
        return self.low <= 0.0 <= self.high

    def as_dict(self) -> dict[str, float | int]:
        return {"mean": self.mean, "sd": self.sd, "low": self.low, "median": self.median,
                "high": self.high, "level": self.level, "n": self.n}


@dataclass(frozen=True, eq=False)
class BootstrapComparison:
    """The figures of every method on every resample (see the module doc).

    Parameters
    ----------
    draws : dict of str to dict of str to ndarray, shape (B,)
        ``draws[method][figure]`` for each figure of the bootstrap's
        ``BOOTSTRAP_FIGURES`` (and ``HELDOUT_FIGURES`` for the sessions with
        held-out sentences).
    n_resamples : int
    seed : int
    level : float
        The intervals' coverage.
    k : int
    """

    draws: dict[str, dict[str, FloatArray]]
    n_resamples: int
    seed: int
    level: float
    k: int

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.draws)

    @property
    def figures(self) -> tuple[str, ...]:
        """The figures drawn: ``BOOTSTRAP_FIGURES``, then the held-out ones."""
        return tuple(next(iter(self.draws.values())))

    def spread(self, method: str, figure: str) -> Spread:
        """The distribution of one method's figure."""
        return Spread.of(self.draws[method][figure], self.level)

    def contrast(self, method: str, reference: str, figure: str) -> Spread:
        """The paired difference ``method − reference`` on the same resamples."""
        return Spread.of(self.draws[method][figure] - self.draws[reference][figure], self.level)

    def as_dict(self, reference: str | None = None) -> dict[str, Any]:
        """JSON-ready: per method and figure a :class:`Spread`; contrasts to ``reference``."""
        ref = reference if reference in self.draws else None
        out: dict[str, Any] = {
            "n_resamples": self.n_resamples, "seed": self.seed, "level": self.level,
            "methods": {m: {f: self.spread(m, f).as_dict() for f in self.figures}
                        for m in self.draws},
            "reference": ref, "contrasts": {},
        }
        if ref is not None:
            for m in self.draws:
                if m == ref:
                    continue
                out["contrasts"][m] = {
                    f: self.contrast(m, ref, f).as_dict()
                    | {"within_noise": self.contrast(m, ref, f).holds_zero}
                    for f in self.figures
                }
        return out

"""The k rules of the region model: how many markers to select.

``k_rule`` is one of:

``"fixed"``           use ``k``;
``"tolerance:TOL"``   the smallest k whose held-out RMS error is below TOL mm;
``"gap"``, ``"gap:KMIN"``
                      the k after which the CPQR |R| diagonal drops most,
                      i.e. argmax |r_kk| / |r_{k+1,k+1}| over
                      KMIN <= k <= max_k (KMIN default 2; fewer than KMIN
                      columns of rank leave k = rank). The lower bound
                      matters: the first ratio |r_11|/|r_22| is large for
                      any data dominated by one motion (the jaw), so
                      without it the rule would always answer k = 1. A
                      diagonal entry below the rank tolerance counts as
                      zero, so an exactly rank-r matrix gives k = r.

:func:`parse_k_rule` reads the text form into a :class:`KRule`;
:func:`gap_k` is the gap rule. The tolerance rule needs the held-out error
curve, so :class:`facestream.calibration.regions.KinematicRegions` applies it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from facestream.calibration.matrix import CalibrationError

__all__ = ["KRule", "gap_k", "parse_k_rule"]


@dataclass(frozen=True)
class KRule:
    """How k is chosen: ``kind`` is ``"fixed"``, ``"tolerance"`` or ``"gap"``.

    Parameters
    ----------
    kind : str
    tolerance_mm : float or None
        Held-out RMS bound of the tolerance rule, mm.
    k_min : int
        Smallest k the gap rule may return (default 2).
    """

    kind: str
    tolerance_mm: float | None = None
    k_min: int = 2

    def __str__(self) -> str:
        if self.kind == "tolerance":
            return f"tolerance:{self.tolerance_mm:g}"
        if self.kind == "gap":
            return f"gap:{self.k_min}"
        return self.kind


def parse_k_rule(text: str | KRule) -> KRule:
    """Parse ``"fixed"``, ``"gap"``, ``"gap:KMIN"`` or ``"tolerance:0.5"`` (mm).

    Examples
    --------
    >>> parse_k_rule("tolerance:0.5")
    KRule(kind='tolerance', tolerance_mm=0.5, k_min=2)
    >>> parse_k_rule("gap:3")
    KRule(kind='gap', tolerance_mm=None, k_min=3)
    """
    if isinstance(text, KRule):
        return text
    t = text.strip().lower()
    if t in ("fixed", "gap"):
        return KRule(t)
    if t.startswith("gap:"):
        try:
            k_min = int(t.split(":", 1)[1])
        except ValueError:
            raise CalibrationError(f"k rule {text!r}: KMIN must be an integer") from None
        if k_min < 1:
            raise CalibrationError(f"k rule {text!r}: KMIN must be >= 1")
        return KRule("gap", k_min=k_min)
    if t.startswith("tolerance:"):
        try:
            tol = float(t.split(":", 1)[1])
        except ValueError:
            raise CalibrationError(f"k rule {text!r}: tolerance must be a number of mm") from None
        if not tol > 0:
            raise CalibrationError(f"k rule {text!r}: tolerance must be > 0 mm")
        return KRule("tolerance", tol)
    raise CalibrationError(f"unknown k rule {text!r}; use fixed, gap, gap:KMIN or tolerance:MM")


def gap_k(r_diag: Sequence[float], max_k: int, *, k_min: int = 2) -> int:
    """The gap rule: the k in ``[k_min, max_k]`` after which |R| drops most.

    Parameters
    ----------
    r_diag : sequence of float
        |diag R| of a full CPQR, non-increasing, mm.
    max_k : int
        Largest k allowed (at most the numerical rank).
    k_min : int
        Smallest k allowed.

    Returns
    -------
    int
        ``argmax_k |r_kk| / |r_{k+1,k+1}|`` over ``k_min <= k <= max_k``
        (an entry of 0 makes the ratio infinite); ``max_k`` when
        ``max_k <= k_min``.
    """
    d = np.abs(np.asarray(r_diag, dtype=np.float64))
    max_k = min(int(max_k), d.size)
    if max_k <= k_min:
        return max(1, max_k)
    if d.size == max_k:  # no r_{max_k+1}: the last k has no ratio
        d = np.append(d, 0.0)
    ks = np.arange(k_min, max_k + 1)
    num, den = d[ks - 1], d[ks]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)
    return int(ks[int(np.argmax(ratio))])

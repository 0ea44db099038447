"""The independent-kinematic-region model (Lucero & Munhall), as an estimator.

Given training sentences, :class:`KinematicRegions` builds the displacement
matrix A (3T x n, see :mod:`facestream.calibration.matrix`), picks k marker columns S
with a selector from :mod:`facestream.calibration.selection` (CPQR by default, the
paper's method) and fits the coefficients

    C (k x n) = argmin ‖A − A_S C‖_F,   with C[:, S] = I exactly,

so that every marker's displacement is a fixed linear combination of the
selected markers' displacements, one scalar per (marker, selected marker)
pair applied to x, y and z alike. Online, the service reconstructs all
markers from the k tracked ones by ``disp_all (n x 3) = Cᵀ · disp_sel (k x 3)``.
Row j of C, drawn over the face, is the j-th independent region (the
paper's Figs. 2-3).

Everything after the one pass over A runs on the n x n factor R
(RᵀR = AᵀA), and the coefficients and error metrics (mm) are computed there:
see :mod:`facestream.calibration.regions_coefficients`. The rules that choose
k (``k_rule``: ``"fixed"``, ``"tolerance:TOL"``, ``"gap"``, ``"gap:KMIN"``) are
in :mod:`facestream.calibration.regions_k_rule`; their names stay importable
from here.

The estimator follows scikit-learn: ``__init__`` stores hyperparameters,
``fit`` validates and sets attributes ending in ``_``, and accessors raise
:class:`NotFittedError` before ``fit``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.gram import StreamedGram, factor_streamed_gram
from facestream.calibration.matrix import (
    CalibrationError,
    DisplacementMatrix,
    RecordingLike,
    build_displacement_matrix,
)
from facestream.calibration.recordings import estimate_rest_pose
from facestream.calibration.regions_coefficients import FloatArray, fit_coefficients, rms_errors
from facestream.calibration.regions_k_rule import KRule, gap_k, parse_k_rule
from facestream.calibration.selection import (
    METHODS,
    SelectionError,
    SelectionResult,
    numerical_rank,
    select,
    triangular_factor,
)

__all__ = [
    "KinematicRegions",
    "NotFittedError",
    "KRule",
    "parse_k_rule",
    "gap_k",
    "fit_coefficients",
    "rms_errors",
]

# A StreamedGram (calibration/gram.py) is AᵀA built one sentence at a time;
# it is already relative to the rest pose it was made with.
TrainingInput = Sequence[RecordingLike] | DisplacementMatrix | StreamedGram | FloatArray


class NotFittedError(CalibrationError, AttributeError):
    """An estimator attribute or method was used before ``fit``."""


@dataclass(frozen=True)
class _Factored:
    r: FloatArray
    n_frames: int
    fro2: float
    n_dropped: int
    sentence_names: tuple[str, ...]


class KinematicRegions:
    """Independent kinematic regions of the face (Lucero & Munhall 2008).

    Parameters
    ----------
    k : int
        Number of selected markers (for ``k_rule="fixed"``; the upper end of
        the curve otherwise unless ``max_k`` is given).
    method : str
        Selector, one of ``cpqr fssr forward backward gks srrqr exhaustive``.
    k_rule : str
        ``"fixed"``, ``"gap"`` or ``"tolerance:MM"``.
    max_k : int, optional
        Largest k on the error curve and for the gap/tolerance rules
        (default ``max(k, min(n, 20))``).
    method_params : dict, optional
        Passed to the selector (``f`` for srrqr, ``objective`` for exhaustive).
    curve : bool
        Compute the error-against-k curve (cheap for CPQR, one selection per
        k otherwise).
    progress : callable, optional
        Called with ``(done, total)`` while the curve is computed.

    Attributes
    ----------
    k_ : int
        The k used.
    selected_indices_ : tuple of int
        Selected columns (0-based layout order), in selection order.
    selected_ids_ : tuple of int
        Their layout ids (``indices + 1`` when fitted on a bare matrix).
    coefficients_ : ndarray, shape (k, n)
        C, rows in selection order, C[:, S] = I.
    sigma_k_ : float
        σ_k(A_S), mm.
    residual_fro_mm_ : float
        ‖A − A_S C‖_F on the training matrix, mm.
    relative_residual_ : float
        ``residual_fro_mm_ / ‖A‖_F``.
    train_rms_mm_, train_rms_per_marker_mm_ : float, ndarray (n,)
    heldout_rms_mm_, heldout_rms_per_marker_mm_ : float or None, ndarray or None
    rest_positions_mm_ : ndarray (n, 3) or None
        The rest pose displacements are measured from (None for a bare A).
    r_diag_ : tuple of float
        |R| diagonal of a full CPQR of A, the basis of the gap rule.
    k_curve_ : list of dict
        Per k: ``k, sigma_k, residual_fro_mm, train_rms_mm, heldout_rms_mm``.
    selection_ : SelectionResult
    n_frames_train_, n_frames_dropped_ : int
        Complete training frames; frames dropped (a marker missing) in the
        training and held-out sentences together.
    n_frames_dropped_train_, n_frames_dropped_heldout_ : int
        The dropped frames of each part (their sum is ``n_frames_dropped_``).
    factor_time_s_, selection_time_s_ : float

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a = rng.normal(size=(300, 3)) @ np.array([[1, 0, 0, .5], [0, 1, 0, .5], [0, 0, 1, 0]])
    >>> model = KinematicRegions(k=3).fit(a)
    >>> sorted(model.selected_indices_), model.coefficients_.shape
    ([0, 1, 2], (3, 4))
    """

    def __init__(
        self,
        k: int = 10,
        method: str = "cpqr",
        *,
        k_rule: str = "fixed",
        max_k: int | None = None,
        method_params: dict[str, Any] | None = None,
        curve: bool = True,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        self.k = k
        self.method = method
        self.k_rule = k_rule
        self.max_k = max_k
        self.method_params = method_params
        self.curve = curve
        self.progress = progress

    # ------------------------------------------------------------------ fitting

    def _factor(self, x: TrainingInput, rest: FloatArray | None, what: str) -> _Factored:
        if isinstance(x, StreamedGram):
            return _Factored(
                factor_streamed_gram(x),
                x.n_frames_used,
                x.fro2_mm2,
                x.n_frames_dropped,
                x.sentence_names,
            )
        if isinstance(x, DisplacementMatrix):
            dm = x
        elif isinstance(x, np.ndarray):
            a = np.asarray(x, dtype=np.float64)
            if a.ndim != 2 or a.shape[0] % 3 != 0:
                raise CalibrationError(
                    f"{what} matrix has shape {a.shape}; expected (3T, n_markers)"
                )
            r = triangular_factor(a)
            return _Factored(r, a.shape[0] // 3, float(np.sum(a * a)), 0, ())
        else:
            recs = list(x)
            if rest is None:
                raise CalibrationError(
                    f"{what}: recordings need a rest pose (pass rest_positions_mm, e.g. from "
                    "facestream.calibration.recordings.estimate_rest_pose)"
                )
            dm = build_displacement_matrix(recs, rest)
        a = dm.matrix_mm
        return _Factored(
            triangular_factor(a),
            dm.n_frames_used,
            float(np.sum(a * a)),
            dm.n_frames_dropped,
            dm.sentence_names,
        )

    def fit(
        self,
        x: TrainingInput,
        *,
        rest_positions_mm: FloatArray | None = None,
        heldout: TrainingInput | None = None,
        marker_ids: Sequence[int] | None = None,
    ) -> KinematicRegions:
        """Select the markers and fit the regions.

        Parameters
        ----------
        x : sequence of Recording, DisplacementMatrix, or ndarray (3T, n)
            Training data.
        rest_positions_mm : ndarray, shape (n, 3), optional
            Rest pose; required for recordings. If recordings are given and
            this is None, ``facestream.calibration.recordings.estimate_rest_pose`` is
            used.
        heldout : like ``x``, optional
            Held-out sentences for the held-out error (and the tolerance rule).
        marker_ids : sequence of int, optional
            Layout ids of the columns (default: a recording's layout, else
            1..n).

        Returns
        -------
        self

        Raises
        ------
        SelectionError, RankDeficientError, CalibrationError
            Unknown method, k out of range, rank(A) < k, no held-out data for
            the tolerance rule, no k meeting the tolerance.
        """
        if self.method not in METHODS:
            raise SelectionError(
                f"unknown selection method {self.method!r}; choose one of {', '.join(METHODS)}"
            )
        rule = parse_k_rule(self.k_rule)
        is_recs = not isinstance(x, (np.ndarray, DisplacementMatrix, StreamedGram))
        if is_recs:
            x = list(x)  # type: ignore[arg-type]  # a generator is read once, here
        if is_recs and rest_positions_mm is None:
            rest_positions_mm = np.asarray(estimate_rest_pose(x), dtype=np.float64)  # type: ignore[arg-type]
        rest = None if rest_positions_mm is None else np.asarray(rest_positions_mm, np.float64)
        t0 = time.perf_counter()
        train = self._factor(x, rest, "training")
        factor_time = time.perf_counter() - t0
        n = train.r.shape[1]
        ho = None if heldout is None else self._factor(heldout, rest, "held-out")
        if ho is not None and ho.r.shape[1] != n:
            raise CalibrationError(
                f"held-out data has {ho.r.shape[1]} markers, training data has {n}"
            )
        if marker_ids is None:
            first = list(x)[0] if is_recs and len(x) else None  # type: ignore[arg-type]
            layout = getattr(first, "layout", None)
            marker_ids = tuple(layout.ids) if layout is not None else tuple(range(1, n + 1))
        ids = tuple(int(i) for i in marker_ids)
        if len(ids) != n:
            raise CalibrationError(f"{len(ids)} marker ids for {n} columns")
        if not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise SelectionError(f"k must be a positive integer, got {self.k!r}")
        if self.k > n:
            raise SelectionError(f"k={self.k} is larger than the number of markers n={n}")
        max_k = int(self.max_k) if self.max_k is not None else max(int(self.k), min(n, 20))
        max_k = min(max_k, n, numerical_rank(train.r))
        params = dict(self.method_params or {})

        _, piv_diag = sla.qr(train.r, mode="r", pivoting=True, check_finite=False)
        r_diag = tuple(float(v) for v in np.abs(np.diag(_)))

        curve: list[dict[str, Any]] = []
        need_curve = self.curve or rule.kind == "tolerance"
        if rule.kind == "tolerance" and ho is None:
            raise CalibrationError("the tolerance rule for k needs held-out sentences")
        if need_curve:
            curve = self._curve(train, ho, max_k, params)

        if rule.kind == "fixed":
            k = int(self.k)
        elif rule.kind == "gap":
            k = gap_k(r_diag, max_k, k_min=rule.k_min)
        else:
            assert rule.tolerance_mm is not None
            ok = [c["k"] for c in curve if c["heldout_rms_mm"] < rule.tolerance_mm]
            if not ok:
                best = min(curve, key=lambda c: c["heldout_rms_mm"])
                raise CalibrationError(
                    f"no k up to {max_k} brings the held-out RMS error below "
                    f"{rule.tolerance_mm:g} mm; the best is {best['heldout_rms_mm']:.3f} mm "
                    f"at k={best['k']}"
                )
            k = int(min(ok))

        sel = select(self.method, train.r, k, **params)
        s = list(sel.indices)
        c = fit_coefficients(train.r, s)
        tr_rms, tr_per = rms_errors(train.r, train.n_frames, s, c)
        resid = math.sqrt(tr_rms**2 * train.n_frames * n)

        self.k_ = k
        self.k_rule_ = str(rule)
        self.selection_: SelectionResult = sel
        self.selected_indices_ = tuple(s)
        self.selected_ids_ = tuple(ids[i] for i in s)
        self.marker_ids_ = ids
        self.coefficients_ = c
        self.sigma_k_ = sel.sigma_k
        self.residual_fro_mm_ = resid
        self.relative_residual_ = resid / math.sqrt(train.fro2) if train.fro2 > 0 else 0.0
        self.train_rms_mm_ = tr_rms
        self.train_rms_per_marker_mm_ = tr_per
        if ho is not None:
            h_rms, h_per = rms_errors(ho.r, ho.n_frames, s, c)
            self.heldout_rms_mm_: float | None = h_rms
            self.heldout_rms_per_marker_mm_: FloatArray | None = h_per
            self.n_frames_heldout_ = ho.n_frames
        else:
            self.heldout_rms_mm_ = None
            self.heldout_rms_per_marker_mm_ = None
            self.n_frames_heldout_ = 0
        self.rest_positions_mm_ = rest
        self.r_diag_ = r_diag
        self.k_curve_ = curve
        self.n_frames_train_ = train.n_frames
        self.n_frames_dropped_train_ = train.n_dropped
        self.n_frames_dropped_heldout_ = ho.n_dropped if ho is not None else 0
        self.n_frames_dropped_ = self.n_frames_dropped_train_ + self.n_frames_dropped_heldout_
        self.train_sentences_ = train.sentence_names
        self.heldout_sentences_ = ho.sentence_names if ho is not None else ()
        self.factor_time_s_ = factor_time
        self.selection_time_s_ = sel.time_s
        self.n_markers_ = n
        return self

    def _curve(
        self, train: _Factored, ho: _Factored | None, max_k: int, params: dict[str, Any]
    ) -> list[dict[str, Any]]:
        # CPQR, GKS... are not nested in general; only CPQR's prefixes are its
        # smaller selections, so other methods are rerun per k. Exhaustive is
        # too costly per k and is charted with strong RRQR instead.
        method = self.method if self.method != "exhaustive" else "srrqr"
        p = params if method == self.method else {}
        nested = method == "cpqr"
        full = select(method, train.r, max_k, **p) if nested else None
        out: list[dict[str, Any]] = []
        for kk in range(1, max_k + 1):
            if full is not None:
                s = list(full.indices[:kk])
            else:
                s = list(select(method, train.r, kk, **p).indices)
            c = fit_coefficients(train.r, s)
            tr, _ = rms_errors(train.r, train.n_frames, s, c)
            h = rms_errors(ho.r, ho.n_frames, s, c)[0] if ho is not None else float("nan")
            sig = float(np.linalg.svd(train.r[:, s], compute_uv=False)[-1])
            out.append(
                {
                    "k": kk,
                    "method": method,
                    "selected_indices": s,
                    "sigma_k": sig,
                    "residual_fro_mm": math.sqrt(tr**2 * train.n_frames * train.r.shape[1]),
                    "train_rms_mm": tr,
                    "heldout_rms_mm": h,
                }
            )
            if self.progress is not None:
                self.progress(kk, max_k)
        return out

    # ------------------------------------------------------------------ use

    def _check_fitted(self) -> None:
        if not hasattr(self, "coefficients_"):
            raise NotFittedError(
                "this KinematicRegions instance is not fitted yet; call fit() first"
            )

    def reconstruct(self, disp_selected_mm: FloatArray) -> FloatArray:
        """All markers' displacements from the selected markers'.

        Parameters
        ----------
        disp_selected_mm : ndarray, shape (k, 3) or (T, k, 3)
            Displacements of the selected markers from rest, selection order, mm.

        Returns
        -------
        ndarray, shape (n, 3) or (T, n, 3)
            ``Cᵀ · disp_selected`` per frame, mm.
        """
        self._check_fitted()
        d = np.asarray(disp_selected_mm, dtype=np.float64)
        k = self.coefficients_.shape[0]
        if d.shape[-2:] != (k, 3):
            raise CalibrationError(
                f"selected displacements have shape {d.shape}; need (..., {k}, 3)"
            )
        return np.asarray(np.einsum("kn,...kc->...nc", self.coefficients_, d))

    def heldout_score(
        self, x: TrainingInput, *, per_marker: bool = False
    ) -> float | tuple[float, FloatArray]:
        """RMS reconstruction error (mm) of the fitted model on other sentences.

        Parameters
        ----------
        x : sequence of Recording, DisplacementMatrix or ndarray (3T, n)
            Recordings use the fitted rest pose.
        per_marker : bool
            Also return the per-marker RMS, shape (n,).
        """
        self._check_fitted()
        f = self._factor(x, self.rest_positions_mm_, "held-out")
        if f.r.shape[1] != self.n_markers_:
            raise CalibrationError(f"data has {f.r.shape[1]} markers, the model {self.n_markers_}")
        overall, per = rms_errors(f.r, f.n_frames, self.selected_indices_, self.coefficients_)
        return (overall, per) if per_marker else overall

    def metrics(self) -> dict[str, Any]:
        """The fit's figures as plain JSON-ready values."""
        self._check_fitted()
        ho_per = self.heldout_rms_per_marker_mm_
        return {
            "k": self.k_,
            "k_rule": self.k_rule_,
            "method": self.method,
            "selected_ids": list(self.selected_ids_),
            "sigma_k": float(self.sigma_k_),
            "residual_fro_mm": float(self.residual_fro_mm_),
            "relative_residual": float(self.relative_residual_),
            "train_rms_mm": float(self.train_rms_mm_),
            "train_rms_per_marker_mm": [float(v) for v in self.train_rms_per_marker_mm_],
            "heldout_rms_mm": None if self.heldout_rms_mm_ is None else float(self.heldout_rms_mm_),
            "heldout_rms_per_marker_mm": None if ho_per is None else [float(v) for v in ho_per],
            "marker_ids": list(self.marker_ids_),
            "r_diag": list(self.r_diag_),
            "k_curve": [
                {
                    "k": c["k"],
                    "method": c["method"],
                    "selected_ids": [self.marker_ids_[i] for i in c["selected_indices"]],
                    "sigma_k": c["sigma_k"],
                    "residual_fro_mm": c["residual_fro_mm"],
                    "train_rms_mm": c["train_rms_mm"],
                    "heldout_rms_mm": None
                    if math.isnan(c["heldout_rms_mm"])
                    else c["heldout_rms_mm"],
                }
                for c in self.k_curve_
            ],
            "n_frames_train": self.n_frames_train_,
            "n_frames_heldout": self.n_frames_heldout_,
            "n_frames_dropped": self.n_frames_dropped_,
            "n_frames_dropped_train": self.n_frames_dropped_train_,
            "n_frames_dropped_heldout": self.n_frames_dropped_heldout_,
            "timing_s": {
                "factor": self.factor_time_s_,
                "selection": self.selection_time_s_,
            },
            "selection_details": _jsonable(self.selection_.details),
        }


_gap_k = gap_k  # old private name


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj

"""How much of a selection comparison is noise: the bootstrap over sentences.

``facestream compare`` says, for example, that CPQR keeps 7 of its 10
markers between two sessions and FSSR 8. Whether that one marker means
anything depends on how much the figures move when the sessions had been
made of other sentences of the same talker. The sentences are the sampling
unit (frames within a sentence are strongly correlated, sentences nearly
independent), so this module resamples *sentences* with replacement, each
session on its own, and reruns the selectors on every resample:

1. Each training sentence s of a session is reduced once to its own Gram
   G_s = A_sᵀA_s about the session's rest pose (the Gram pass of
   :mod:`facestream.calibration.gram` on that sentence alone). The Gram
   of a resample that takes sentence s c_s times is Σ_s c_s G_s exactly, so
   no sentence is reloaded or restacked; a resample costs one n x n weighted
   sum and one Cholesky factor.
2. On resample i, sessions a and b get independent multinomial counts
   (T sentences drawn from T, equal chances), from one seeded generator:
   the same seed gives the same resamples, bit for bit.
3. Every method runs on the same pair of resampled factors, so differences
   between methods are *paired*: their spread is that of the difference, not
   of each figure alone.
4. Per resample and method: σ_k and the residual ‖A − A_S C‖_F on each
   session, and the stability figures of
   :func:`facestream.calibration.stability.compare_selections` (overlap,
   mean matched distance, the transfer regret over the best residual on b
   *among the methods bootstrapped*, and the same-method regret); with a
   session's held-out sentences (resampled on their own), the held-out RMS
   error of the model fitted on the resampled training sentences.

The summary of a figure is its bootstrap mean, standard deviation (the
standard error of the full-data figure) and the percentile interval (95 %
by default). A difference between two methods is *within the noise* when its
interval holds 0.

What is held fixed: the rest pose and each sentence's dropped frames are
those of the full data (the bootstrap is conditional on the loading step).
Budgeted searches (``exhaustive``, ``optimal``) are not bootstrapped: they
would run their budget on every resample.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from facestream.calibration.bootstrap_summary import BootstrapComparison, Spread
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.selection import SelectionError, select
from numpy.typing import NDArray

__all__ = [
    "BOOTSTRAP_FIGURES",
    "HELDOUT_FIGURES",
    "DEFAULT_RESAMPLES",
    "NOT_BOOTSTRAPPED",
    "BootstrapComparison",
    "SentenceGrams",
    "Spread",
    "bootstrap_compare",
    "resample_counts",
    "sentence_grams",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_RESAMPLES = 200
#: Time allowed for one worker's chunk of resamples, s (a few resamples of the slowest method).
WORKER_CHUNK_TIMEOUT_S = 3600.0
#: Methods left out of the bootstrap: each run spends a search budget.
NOT_BOOTSTRAPPED = ("exhaustive", "optimal")
#: The figures drawn per resample and method (the keys of ``BootstrapComparison.draws``).
BOOTSTRAP_FIGURES = (
    "overlap",
    "mean_matched_distance_mm",
    "transfer_regret",
    "transfer_regret_same_method",
    "sigma_k_a",
    "sigma_k_b",
    "residual_a_mm",
    "residual_b_mm",
)
#: Added when a session's held-out sentences are given: the held-out RMS reconstruction
#: error (mm) of the model fitted on the resampled training sentences, on resampled held-out
#: sentences.
HELDOUT_FIGURES = ("heldout_rms_a_mm", "heldout_rms_b_mm")


@dataclass(frozen=True, eq=False)
class SentenceGrams:
    """Each sentence's own AᵀA about one rest pose: what a resample sums.

    Parameters
    ----------
    grams_mm2 : ndarray, shape (T, n, n)
        A_sᵀA_s of sentence s (displacements from the rest pose), mm².
    n_frames : ndarray of int, shape (T,)
        Complete frames of each sentence.
    names : tuple of str, length T
    """

    grams_mm2: FloatArray
    n_frames: IntArray
    names: tuple[str, ...]

    @property
    def n_sentences(self) -> int:
        return int(self.grams_mm2.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.grams_mm2.shape[1])

    def total(self) -> FloatArray:
        """AᵀA of all the sentences once each, shape (n, n)."""
        out: FloatArray = self.grams_mm2.sum(axis=0)
        return out

    def resampled(self, counts: IntArray) -> FloatArray:
        """AᵀA of resamples that take sentence s ``counts[..., s]`` times.

        Parameters
        ----------
        counts : ndarray of int, shape (T,) or (B, T)

        Returns
        -------
        ndarray, shape (n, n) or (B, n, n)
        """
        c = np.asarray(counts, dtype=np.float64)
        if c.shape[-1] != self.n_sentences:
            raise CalibrationError(
                f"counts for {c.shape[-1]} sentences, the session has {self.n_sentences}"
            )
        out: FloatArray = np.tensordot(c, self.grams_mm2, axes=([-1], [0]))
        return out


def sentence_grams(recordings: Sequence[Any], rest_positions_mm: FloatArray) -> SentenceGrams:
    """Reduce loaded sentences to their own Grams about ``rest_positions_mm``.

    Parameters
    ----------
    recordings : sequence of Recording
        Each with ``name`` and ``positions_mm`` (n_frames, n, 3), head
        coordinates, mm, NaN = missing (frames with a NaN are dropped, as
        :func:`~facestream.calibration.matrix.build_displacement_matrix` does).
    rest_positions_mm : ndarray, shape (n, 3)

    Returns
    -------
    SentenceGrams

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> pos = np.random.default_rng(0).normal(size=(2, 30, 4, 3))
    >>> recs = [SimpleNamespace(name=f"s{i}", positions_mm=p) for i, p in enumerate(pos)]
    >>> sg = sentence_grams(recs, np.zeros((4, 3)))
    >>> a = pos.reshape(60, 4, 3).transpose(2, 0, 1).reshape(180, 4)
    >>> sg.n_sentences, bool(np.allclose(sg.total(), a.T @ a))
    (2, True)
    """
    # Lazy: gram imports the loader (scipy.interpolate); compare --help reads this module.
    from facestream.calibration.gram import MomentSum, sentence_moments

    if len(recordings) == 0:
        raise CalibrationError("no sentences to bootstrap")
    grams, frames = [], []
    for r in recordings:
        m = sentence_moments(r.positions_mm, r.name)
        one = MomentSum(m.mean_mm.shape[1])
        one.add(m)
        frames.append(m.n_frames_used)
        # A sentence without a complete frame adds nothing to any resample.
        grams.append(one.gram(rest_positions_mm).gram_mm2 if m.n_frames_used
                     else np.zeros((one.n_markers, one.n_markers)))
    return SentenceGrams(
        grams_mm2=np.stack(grams),
        n_frames=np.array(frames, dtype=np.int64),
        names=tuple(r.name for r in recordings),
    )


def resample_counts(n_sentences: int, n_resamples: int, rng: np.random.Generator) -> IntArray:
    """How often each sentence is drawn in each resample (with replacement).

    Parameters
    ----------
    n_sentences : int
        T; every resample draws T sentences.
    n_resamples : int
        B.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray of int, shape (B, T)
        Each row sums to T.
    """
    if n_sentences < 1:
        raise CalibrationError("no sentences to resample")
    p = np.full(n_sentences, 1.0 / n_sentences)
    out: IntArray = rng.multinomial(n_sentences, p, size=int(n_resamples)).astype(np.int64)
    return out


def bootstrap_compare(
    grams_a: SentenceGrams,
    grams_b: SentenceGrams,
    methods: Sequence[str],
    k: int,
    *,
    positions_mm: FloatArray,
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    level: float = 0.95,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    params_b: Mapping[str, Mapping[str, Any]] | None = None,
    progress: Callable[[int, int], None] | None = None,
    workers: int = 1,
    heldout_a: SentenceGrams | None = None,
    heldout_b: SentenceGrams | None = None,
) -> BootstrapComparison:
    """Run the selectors on resamples of each session's sentences.

    Parameters
    ----------
    grams_a, grams_b : SentenceGrams
        The training sentences of sessions a and b (same markers).
    methods : sequence of str
        Selectors (:data:`facestream.calibration.selection.METHODS`, less
        :data:`NOT_BOOTSTRAPPED`).
    k : int
    positions_mm : ndarray, shape (n, 3)
        Marker positions for the matched distance (the layout's nominal rest).
    n_resamples : int
        B (default 200).
    seed : int
        Seed of the resampling generator (``numpy.random.default_rng``).
    level : float
        Coverage of the percentile intervals.
    params : mapping of method to mapping, optional
        Keyword arguments of :func:`~facestream.calibration.selection.select`
        per method (e.g. ``{"srrqr": {"f": 2.0}}``, constraints).
    params_b : mapping of method to mapping, optional
        The same for session b, where it differs (constraints built from b's
        rest pose); default ``params``.
    progress : callable (done, total), optional
    heldout_a, heldout_b : SentenceGrams, optional
        Each session's held-out sentences (Grams about the training rest pose),
        resampled on their own: adds :data:`HELDOUT_FIGURES`.
    workers : int
        Processes (default 1: this one). More run chunks of resamples in the
        C3D reader's guarded worker pool; the draws are the same for any count
        (every resample depends only on its own counts).

    Returns
    -------
    BootstrapComparison

    Raises
    ------
    CalibrationError
        No resamples, markers that differ between the sessions (or their
        held-out sentences), a budgeted method, or a resample whose sentences
        fall short of rank k (it is named).
    """
    ms = list(methods)
    bad = [m for m in ms if m in NOT_BOOTSTRAPPED]
    if bad:
        raise CalibrationError(f"{', '.join(bad)} cannot be bootstrapped (a search budget per run)")
    if not ms:
        raise CalibrationError("no methods to bootstrap")
    if n_resamples < 2:
        raise CalibrationError(f"the bootstrap needs at least 2 resamples, got {n_resamples}")
    if grams_a.n_markers != grams_b.n_markers:
        raise CalibrationError(
            f"session a has {grams_a.n_markers} markers, session b {grams_b.n_markers}"
        )
    if not 0.0 < level < 1.0:
        raise CalibrationError(f"interval level {level} is not in (0, 1)")
    for ses, g in (("a", heldout_a), ("b", heldout_b)):
        if g is not None and g.n_markers != grams_a.n_markers:
            raise CalibrationError(f"session {ses}'s held-out sentences have {g.n_markers} "
                                   f"markers, its training sentences {grams_a.n_markers}")
    rng = np.random.default_rng(seed)
    counts_a = resample_counts(grams_a.n_sentences, n_resamples, rng)
    counts_b = resample_counts(grams_b.n_sentences, n_resamples, rng)
    # Drawn after the training counts, so that adding held-out sentences leaves those alone.
    ho = {ses: (g, resample_counts(g.n_sentences, n_resamples, rng))
          for ses, g in (("a", heldout_a), ("b", heldout_b)) if g is not None}
    figures = BOOTSTRAP_FIGURES + tuple(f"heldout_rms_{ses}_mm" for ses in ho)
    kw = {m: dict((params or {}).get(m, {})) for m in ms}
    kw_b = kw if params_b is None else {m: dict(params_b.get(m, {})) for m in ms}
    n_workers = max(1, int(workers))
    # Chunks of resamples: one at a time in this process (progress per resample), a few per
    # worker otherwise (each chunk carries both sessions' Grams, ~2 x 8 T n² bytes).
    size = 1 if n_workers == 1 else max(1, -(-n_resamples // (4 * n_workers)))
    jobs = [_Chunk(grams_a, grams_b, counts_a[i:i + size], counts_b[i:i + size], i, tuple(ms),
                   k, kw, kw_b, np.asarray(positions_mm, dtype=np.float64),
                   {ses: (g, c[i:i + size]) for ses, (g, c) in ho.items()})
            for i in range(0, n_resamples, size)]
    parts: list[dict[str, FloatArray]] = []
    if n_workers == 1:
        for job in jobs:
            parts.append(_raise_error(_run_chunk(job)))
            if progress is not None:
                progress(min(job.first + size, n_resamples), n_resamples)
    else:
        from facestream.calibration.c3d_worker import C3DWorkerPool

        # The reader's guarded pool runs any picklable function; a chunk's time is unknown.
        with C3DWorkerPool(max_workers=n_workers, timeout_s=WORKER_CHUNK_TIMEOUT_S) as pool:
            for w in range(0, len(jobs), n_workers):
                window = jobs[w:w + n_workers]
                names = [f"bootstrap resamples {j.first + 1}-{j.first + len(j.counts_a)}"
                         for j in window]
                for out in pool.map(_run_chunk, window, names):
                    parts.append(_raise_error(out))
                if progress is not None:
                    progress(min(window[-1].first + size, n_resamples), n_resamples)
    draws = {m: {f: np.concatenate([p[m][:, j] for p in parts])
                 for j, f in enumerate(figures)} for m in ms}
    return BootstrapComparison(draws, int(n_resamples), int(seed), float(level), int(k))


def _drawn(grams: SentenceGrams, counts: IntArray) -> str:
    """The sentences a resample drew, e.g. "3 distinct: s01 x2, s04, s05"."""
    picked = [(grams.names[j], int(c)) for j, c in enumerate(counts) if c]
    shown = ", ".join(f"{n} x{c}" if c > 1 else n for n, c in picked[:6])
    more = ", ..." if len(picked) > 6 else ""
    return f"{len(picked)} distinct sentences: {shown}{more}"


@dataclass(frozen=True, eq=False)
class _Chunk:
    """Consecutive resamples, everything a worker needs to run them."""

    grams_a: SentenceGrams
    grams_b: SentenceGrams
    counts_a: IntArray
    counts_b: IntArray
    first: int
    methods: tuple[str, ...]
    k: int
    kw: dict[str, dict[str, Any]]
    kw_b: dict[str, dict[str, Any]]
    positions_mm: FloatArray
    heldout: dict[str, tuple[SentenceGrams, IntArray]]


def _run_chunk(job: _Chunk) -> dict[str, FloatArray] | CalibrationError:
    """The figures of a chunk's resamples, per method (c, number of figures).

    A selector that fails comes back as a value (a worker's exception would reach the
    caller as a reader's error).
    """
    # Lazy: scipy.stats and the loader cost ~0.8 s of imports; compare --help reads this module.
    from facestream.calibration.gram import factor_streamed_gram
    from facestream.calibration.regions_coefficients import fit_coefficients, rms_errors
    from facestream.calibration.stability import compare_selections

    n_fig = len(BOOTSTRAP_FIGURES) + len(job.heldout)
    out = {m: np.empty((len(job.counts_a), n_fig)) for m in job.methods}
    for c, (ca, cb) in enumerate(zip(job.counts_a, job.counts_b, strict=True)):
        r_a = factor_streamed_gram(job.grams_a.resampled(ca))
        r_b = factor_streamed_gram(job.grams_b.resampled(cb))
        try:
            runs = {m: (select(m, r_a, job.k, **job.kw[m]), select(m, r_b, job.k, **job.kw_b[m]))
                    for m in job.methods}
        except SelectionError as exc:
            return CalibrationError(
                f"bootstrap resample {job.first + c + 1} ({_drawn(job.grams_a, ca)} of session "
                f"a; {_drawn(job.grams_b, cb)} of b): {exc}; the full data have just enough "
                f"rank for k={job.k}: choose a smaller k, train on more sentences, or pass "
                "--bootstrap 0"
            )
        best_b = min(rb.residual_fro for _, rb in runs.values())
        for m, (ra, rb) in runs.items():
            st = compare_selections(list(ra.indices), list(rb.indices), r_a=r_a, r_b=r_b,
                                    positions_mm=job.positions_mm, best_residual_b=best_b)
            out[m][c, :len(BOOTSTRAP_FIGURES)] = (
                st.overlap, st.mean_matched_distance_mm, st.transfer_regret,
                st.transfer_regret_same_method, ra.sigma_k, rb.sigma_k,
                ra.residual_fro, rb.residual_fro)
        for j, (ses, (g, counts)) in enumerate(job.heldout.items()):
            r_ho = factor_streamed_gram(g.resampled(counts[c]))
            frames = int(counts[c] @ g.n_frames)
            r_tr = r_a if ses == "a" else r_b
            for m, pair in runs.items():
                sel = list(pair[0 if ses == "a" else 1].indices)
                coef = fit_coefficients(r_tr, sel)
                out[m][c, len(BOOTSTRAP_FIGURES) + j] = rms_errors(r_ho, frames, sel, coef)[0]
    return out


def _raise_error(out: Any) -> dict[str, FloatArray]:
    """A chunk's figures, or its error raised here (a worker's failure included)."""
    if isinstance(out, Exception):
        raise out if isinstance(out, CalibrationError) else CalibrationError(str(out))
    figures: dict[str, FloatArray] = out
    return figures

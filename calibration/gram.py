"""AᵀA one sentence at a time: the streaming reduction of the displacement matrix.

Every selector, the coefficients and every metric read A (3T x n) only
through AᵀA (:mod:`facestream.calibration.matrix` says why), so A itself
never has to exist. This module builds AᵀA from one sentence at a time, in
memory bounded by one sentence plus a few n x n matrices, whatever the
corpus size.

The rest pose is not known until every training sentence has been read (it
is a median over their opening frames), so each sentence is reduced to
moments that do not depend on it. For coordinate c (x, y, z) and the N
complete frames p_1..p_N (n-vectors) of the sentences seen so far, keep

    N,   the mean μ_c = (1/N) Σ p_t,   the scatter S_c = Σ (p_t − μ_c)(p_t − μ_c)ᵀ.

Two such sums merge exactly (Chan, Golub & LeVeque 1979):

    N = N_a + N_b,  δ = μ_b − μ_a,  μ = μ_a + δ N_b / N,  S = S_a + S_b + (N_a N_b / N) δ δᵀ,

and once the rest pose r is known,

    AᵀA = Σ_c [ S_c + N (μ_c − r_c)(μ_c − r_c)ᵀ ]

exactly (the x, y and z blocks of A are stacked, so their Grams add).
Centring each sentence on its own mean keeps the rounding at the level of
the displacements (a few mm), not of the positions (~100 mm): the result
equals the in-memory ``A.T @ A`` to about 1e-14 relative. The scatter of
a sentence is ``X.T @ X`` on the centred block, which numpy hands to BLAS
``dsyrk`` (one triangle), since both operands are the same buffer.

Finiteness is checked per sentence: a frame with any NaN is dropped and
counted, as :func:`~facestream.calibration.matrix.build_displacement_matrix`
does; no m x n boolean array is ever formed.

Loading. :func:`stream_sentences` loads the files in worker processes (the
C3D reader's pool, :class:`facestream.calibration.c3d_worker.C3DWorkerPool`,
one worker per core), a window of files at a time, and reduces each to its
:class:`SentenceMoments` there; only the moments and the few opening frames
that the rest pose needs travel back. Results are merged in file order, so
the sums are the same to the bit whatever the worker count.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.c3d_worker import C3DWorkerPool
from facestream.calibration.layout import Layout
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.recordings import (
    Recording,
    RecordingError,
    load_label_map,
    load_recording,
)
from facestream.calibration.rest_pose import complete_frame_means
from facestream.calibration.selection_factor import factor_from_gram
from numpy.typing import NDArray

__all__ = [
    "MomentSum",
    "SentenceLoad",
    "SentenceMoments",
    "StreamedGram",
    "factor_streamed_gram",
    "sentence_moments",
    "stream_sentences",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SentenceMoments:
    """The moments of one sentence's complete frames, per coordinate.

    Parameters
    ----------
    name : str
    n_frames_used : int
        Complete frames (every marker finite).
    n_frames_dropped : int
        Frames with at least one NaN marker.
    mean_mm : ndarray, shape (3, n)
        Mean position of each marker, x, y and z rows, mm.
    scatter_mm2 : ndarray, shape (3, n, n)
        ``Σ (p − mean)(p − mean)ᵀ`` over the complete frames, per coordinate, mm².
    """

    name: str
    n_frames_used: int
    n_frames_dropped: int
    mean_mm: FloatArray
    scatter_mm2: FloatArray


def sentence_moments(positions_mm: FloatArray, name: str = "") -> SentenceMoments:
    """Reduce one sentence to the moments of its complete frames.

    Parameters
    ----------
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        Layout order, head coordinates, NaN = missing.
    name : str

    Returns
    -------
    SentenceMoments

    Examples
    --------
    >>> import numpy as np
    >>> m = sentence_moments(np.arange(24.0).reshape(4, 2, 3), "s")
    >>> m.n_frames_used, m.mean_mm.shape, m.scatter_mm2.shape
    (4, (3, 2), (3, 2, 2))
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise CalibrationError(
            f"sentence {name!r}: positions have shape {pos.shape}, expected (n_frames, n, 3)"
        )
    complete = np.all(np.isfinite(pos), axis=(1, 2))
    used, mean = complete_frame_means(pos)
    n = pos.shape[1]
    scatter = np.zeros((3, n, n))
    if used:
        kept = pos[complete]
        for c in range(3):
            x = np.ascontiguousarray(kept[:, :, c])
            x -= mean[c]
            scatter[c] = x.T @ x  # same buffer: numpy calls dsyrk
    return SentenceMoments(name, used, int(pos.shape[0] - used), mean, scatter)


@dataclass(frozen=True, eq=False)
class StreamedGram:
    """AᵀA of the displacement matrix, built without A.

    Parameters
    ----------
    gram_mm2 : ndarray, shape (n, n)
        AᵀA for A as :func:`~facestream.calibration.matrix.build_displacement_matrix`
        stacks it (displacements from the rest pose given), mm².
    n_frames_used, n_frames_dropped : int
    sentence_names : tuple of str
    frames_per_sentence : tuple of int
    """

    gram_mm2: FloatArray
    n_frames_used: int
    n_frames_dropped: int
    sentence_names: tuple[str, ...]
    frames_per_sentence: tuple[int, ...]

    @property
    def n_markers(self) -> int:
        return int(self.gram_mm2.shape[0])

    @property
    def fro2_mm2(self) -> float:
        """‖A‖_F², the trace of AᵀA."""
        return float(np.trace(self.gram_mm2))


class MomentSum:
    """A running sum of sentence moments, merged in the order they are added.

    Parameters
    ----------
    n_markers : int

    Examples
    --------
    >>> import numpy as np
    >>> pos = np.random.default_rng(0).normal(size=(50, 4, 3))
    >>> acc = MomentSum(4)
    >>> acc.add(sentence_moments(pos[:20], "a")); acc.add(sentence_moments(pos[20:], "b"))
    >>> rest = np.zeros((4, 3))
    >>> a = pos.transpose(2, 0, 1).reshape(150, 4)
    >>> bool(np.allclose(acc.gram(rest).gram_mm2, a.T @ a))
    True
    """

    def __init__(self, n_markers: int) -> None:
        self.n_markers = int(n_markers)
        self._count = 0
        self._mean = np.zeros((3, self.n_markers))
        self._scatter = np.zeros((3, self.n_markers, self.n_markers))
        self._dropped = 0
        self._names: list[str] = []
        self._frames: list[int] = []

    def add(self, m: SentenceMoments) -> None:
        """Merge one sentence (Chan, Golub & LeVeque's pairwise update)."""
        if m.mean_mm.shape != (3, self.n_markers):
            raise CalibrationError(
                f"sentence {m.name!r} has {m.mean_mm.shape[1]} markers, expected {self.n_markers}"
            )
        self._names.append(m.name)
        self._frames.append(m.n_frames_used)
        self._dropped += m.n_frames_dropped
        self._combine(m.n_frames_used, m.mean_mm, m.scatter_mm2)

    def merge(self, other: MomentSum) -> None:
        """Merge another running sum after this one's sentences (the same update)."""
        if other.n_markers != self.n_markers:
            raise CalibrationError(
                f"cannot merge moments of {other.n_markers} markers into {self.n_markers}"
            )
        self._names.extend(other._names)
        self._frames.extend(other._frames)
        self._dropped += other._dropped
        self._combine(other._count, other._mean, other._scatter)

    def _combine(self, nb: int, mean_mm: FloatArray, scatter_mm2: FloatArray) -> None:
        # Chan, Golub & LeVeque: the scatter of the union is both scatters plus
        # the spread of the two means, weighted na nb / (na + nb).
        if nb == 0:
            return
        na = self._count
        total = na + nb
        delta = mean_mm - self._mean
        self._scatter += scatter_mm2
        if na:
            w = na * nb / total
            self._scatter += w * (delta[:, :, None] * delta[:, None, :])
        self._mean += delta * (nb / total)
        self._count = total

    @property
    def n_frames_used(self) -> int:
        return self._count

    def gram(self, rest_positions_mm: FloatArray) -> StreamedGram:
        """AᵀA of the displacements from ``rest_positions_mm``.

        Parameters
        ----------
        rest_positions_mm : ndarray, shape (n, 3)

        Returns
        -------
        StreamedGram

        Raises
        ------
        CalibrationError
            No complete frame, or a rest pose of the wrong shape or not finite.
        """
        rest = np.asarray(rest_positions_mm, dtype=np.float64)
        if rest.shape != (self.n_markers, 3):
            raise CalibrationError(
                f"rest pose has shape {rest.shape}, expected ({self.n_markers}, 3)"
            )
        if not np.all(np.isfinite(rest)):
            bad = np.flatnonzero(~np.all(np.isfinite(rest), axis=1))
            raise CalibrationError(f"rest pose is not finite for marker column(s) {bad.tolist()}")
        if self._count == 0:
            names = ", ".join(self._names) or "none"
            raise CalibrationError(f"no frame with every marker present in recordings {names}")
        d = self._mean - rest.T  # (3, n)
        g = self._scatter.sum(axis=0) + self._count * (d.T @ d)
        g = 0.5 * (g + g.T)  # exact symmetry (the rank-one terms round independently)
        return StreamedGram(
            gram_mm2=g,
            n_frames_used=self._count,
            n_frames_dropped=self._dropped,
            sentence_names=tuple(self._names),
            frames_per_sentence=tuple(self._frames),
        )


def factor_streamed_gram(gram: StreamedGram | FloatArray) -> FloatArray:
    """The triangular factor R (RᵀR = AᵀA) from a streamed Gram.

    Cholesky, as :func:`facestream.calibration.selection_factor.triangular_factor`
    does for well-conditioned A (cond(A) <= 1e3, face data ≈ 1e2); its relative
    error is about cond(A)² · eps, so from a Gram alone the factor is good to
    1e-6 up to cond(A) ≈ 1e5. A semidefinite Gram (rank-deficient A) falls back
    to the pivoted Cholesky of
    :func:`~facestream.calibration.selection_factor.factor_from_gram`.

    Parameters
    ----------
    gram : StreamedGram or ndarray, shape (n, n)

    Returns
    -------
    ndarray, shape (n, n)

    Raises
    ------
    CalibrationError
        A Gram that is not finite (non-finite data got past the frame check,
        or values too large to square).
    """
    g = gram.gram_mm2 if isinstance(gram, StreamedGram) else np.asarray(gram, dtype=np.float64)
    if not np.all(np.isfinite(g)):
        raise CalibrationError("AᵀA is not finite: the data hold infinite or huge values")
    try:
        r = sla.cholesky(g, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return factor_from_gram(g)
    out: FloatArray = np.triu(r)
    return out


# ------------------------------------------------------------------ loading in workers


@dataclass(frozen=True, eq=False)
class SentenceLoad:
    """One loaded sentence as it comes back from a worker.

    Parameters
    ----------
    moments : SentenceMoments
    head : Recording
        The recording with only its opening frames (what the rest pose reads:
        the first ``quiet_ms``, or up to the end of ``frame_range``), or with
        none when the file is not one the rest pose is taken from
        (``rest_from``), and its name, path, rate and load report.
    """

    moments: SentenceMoments
    head: Recording


_Job = tuple[str, Layout, dict[str, Any], int | None, float, bool]


def _load_one(job: _Job) -> SentenceLoad | Exception:
    """Worker side: load one file and reduce it (errors come back as values)."""
    path, layout, load_kwargs, rest_stop, quiet_ms, want_head = job
    try:
        rec = load_recording(path, layout, **load_kwargs)
        keep = rest_stop if rest_stop is not None else max(1, round(quiet_ms * 1e-3 * rec.rate_hz))
        keep = keep if want_head else 0
        head = replace(rec, positions_mm=np.array(rec.positions_mm[:keep]))
        return SentenceLoad(sentence_moments(rec.positions_mm, rec.name), head)
    except (RecordingError, CalibrationError) as exc:
        return exc


def stream_sentences(
    paths: Sequence[str | Path],
    layout: Layout,
    *,
    load_kwargs: Mapping[str, Any] | None = None,
    rest_frame_range: tuple[int, int] | None = None,
    quiet_ms: float = 250.0,
    max_workers: int | None = None,
    window: int | None = None,
    rest_from: Collection[int] | None = None,
) -> Iterator[SentenceLoad]:
    """Load sentence files in worker processes and yield them reduced, in file order.

    Parameters
    ----------
    paths : sequence of str or Path
        Sentence files (C3D or TRC), in sentence order.
    layout : Layout
    load_kwargs : mapping, optional
        Passed to :func:`~facestream.calibration.recordings.load_recording`
        (a label map given as a path is read once, here).
    rest_frame_range : (start, stop), optional
        The rest pose's frame range (keep frames up to ``stop``); default: the
        first ``quiet_ms`` of each file.
    quiet_ms : float
    max_workers : int, optional
        Worker processes; default one per core.
    window : int, optional
        Files in flight at once (default 4 per worker). Memory: one file per
        worker, plus ``window`` results of 3 n² doubles and a few frames.
    rest_from : collection of int, optional
        Positions in ``paths`` of the files whose opening frames come back
        (default: every file); the others come back with none, so that what
        a caller keeps for the rest pose need not grow with the corpus.

    Yields
    ------
    SentenceLoad
        One per file, in the order of ``paths``.

    Raises
    ------
    RecordingError
        The first file, in order, that cannot be loaded (the message names it).
    """
    kw = dict(load_kwargs or {})
    if isinstance(kw.get("label_map"), (str, Path)):
        kw["label_map"] = load_label_map(kw["label_map"])
    stop = None if rest_frame_range is None else int(rest_frame_range[1])
    workers = max_workers or os.cpu_count() or 1
    step = max(1, window or 4 * workers)
    files = [Path(p) for p in paths]
    with C3DWorkerPool(max_workers=workers) as pool:
        for start in range(0, len(files), step):
            chunk = files[start : start + step]
            jobs = [
                (os.path.abspath(p), layout, kw, stop, float(quiet_ms),
                 rest_from is None or start + i in rest_from)
                for i, p in enumerate(chunk)
            ]
            sizes = [_size_mb(p) for p in chunk]
            for path, out in zip(
                chunk, pool.map(_load_one, jobs, chunk, sizes_mb=sizes), strict=True
            ):
                if isinstance(out, Exception):
                    raise out
                # The worker loaded the absolute path; keep the caller's spelling.
                yield replace(out, head=replace(out.head, path=path))


def _size_mb(path: Path) -> float:
    try:
        return path.stat().st_size / 1e6
    except OSError:
        return 0.0

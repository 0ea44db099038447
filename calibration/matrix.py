"""The displacement matrix A and the sentence split.

Lucero & Munhall model a talker's face by the displacement of every marker
from its rest (neutral) position. For a set of training sentences the
displacements are concatenated in time and arranged as one matrix

    A  (3T x n):  column j = [dx_j(1..T); dy_j(1..T); dz_j(1..T)]

where T is the number of usable frames over all sentences and n the number
of markers, in layout order. One column per marker (rather than one per
coordinate) gives one scalar coefficient per (marker, selected marker) pair,
as in the paper. The row order does not matter to anything downstream: all
selectors, the coefficients and every metric depend on A only through AᵀA,
which a row permutation leaves unchanged.

A frame in which any marker is missing (NaN) cannot contribute a full row
triple without inventing data, so it is dropped and counted; the count is
reported so that a badly tracked session is visible rather than silent.

Sentence numbers are 1-based positions in the sorted list of a session's
sentence files (see ``docs/architecture.md``). The paper trains on 1-30 and
animates 31-50; :func:`parse_sentence_range` (the one parser of sentence
range text, for every command) and :func:`split_sentences` implement that
split and reject empty, overlapping or out-of-range ranges.

This module imports numpy only.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CalibrationError",
    "SentenceRangeError",
    "RecordingLike",
    "DisplacementMatrix",
    "build_displacement_matrix",
    "parse_sentence_range",
    "split_sentences",
    "DEFAULT_TRAIN_RANGE",
    "DEFAULT_HELDOUT_RANGE",
]

DEFAULT_TRAIN_RANGE = "1-30"
DEFAULT_HELDOUT_RANGE = "31-50"


class CalibrationError(ValueError):
    """Base of the calibration errors raised by the region-model code."""


class SentenceRangeError(CalibrationError):
    """A sentence range is malformed, empty, out of range, or overlaps another."""


class RecordingLike(Protocol):
    """What the matrix builder needs of a ``facestream.calibration.recordings.Recording``."""

    @property
    def name(self) -> str: ...

    @property
    def positions_mm(self) -> NDArray[np.float64]: ...


@dataclass(frozen=True, eq=False)
class DisplacementMatrix:
    """The stacked displacement matrix of a set of sentences.

    Parameters
    ----------
    matrix_mm : ndarray, shape (3 * n_frames_used, n_markers)
        A: x, then y, then z displacement series (mm) of each marker, over
        all sentences concatenated.
    n_frames_used : int
        T, frames kept (every marker present).
    n_frames_dropped : int
        Frames left out because at least one marker was NaN.
    sentence_names : tuple of str
        Names of the recordings, in the order they were stacked.
    frames_per_sentence : tuple of int
        Usable frames contributed by each sentence.
    """

    matrix_mm: NDArray[np.float64]
    n_frames_used: int
    n_frames_dropped: int
    sentence_names: tuple[str, ...]
    frames_per_sentence: tuple[int, ...]

    @property
    def n_markers(self) -> int:
        return int(self.matrix_mm.shape[1])


def build_displacement_matrix(
    recordings: Sequence[RecordingLike], rest_positions_mm: NDArray[np.float64]
) -> DisplacementMatrix:
    """Stack the displacements of several sentences into A (3T x n).

    Parameters
    ----------
    recordings : sequence of Recording
        Each with ``positions_mm`` of shape (n_frames, n_markers, 3), mm,
        layout order, head coordinates, NaN for missing.
    rest_positions_mm : ndarray, shape (n_markers, 3)
        The rest pose the displacements are measured from (mm).

    Returns
    -------
    DisplacementMatrix

    Raises
    ------
    CalibrationError
        No recordings, shapes that disagree (the message names the
        recording), or no complete frame at all.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> rec = SimpleNamespace(name="s01", positions_mm=np.ones((4, 2, 3)))
    >>> dm = build_displacement_matrix([rec], np.zeros((2, 3)))
    >>> dm.matrix_mm.shape, dm.n_frames_used
    ((12, 2), 4)
    """
    if len(recordings) == 0:
        raise CalibrationError("no recordings to build the displacement matrix from")
    rest = np.asarray(rest_positions_mm, dtype=np.float64)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise CalibrationError(f"rest pose has shape {rest.shape}, expected (n_markers, 3)")
    if not np.all(np.isfinite(rest)):
        bad = np.flatnonzero(~np.all(np.isfinite(rest), axis=1))
        raise CalibrationError(f"rest pose is not finite for marker column(s) {bad.tolist()}")
    n = rest.shape[0]
    blocks: list[NDArray[np.float64]] = []
    dropped = 0
    per_sentence: list[int] = []
    for rec in recordings:
        pos = np.asarray(rec.positions_mm, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[1:] != (n, 3):
            raise CalibrationError(
                f"recording {rec.name!r}: positions have shape {pos.shape}, "
                f"expected (n_frames, {n}, 3) to match the rest pose"
            )
        complete = np.all(np.isfinite(pos), axis=(1, 2))
        dropped += int(pos.shape[0] - np.count_nonzero(complete))
        disp = pos[complete] - rest[None, :, :]
        per_sentence.append(int(disp.shape[0]))
        blocks.append(disp)
    disp_all = np.concatenate(blocks, axis=0)  # (T, n, 3)
    t = disp_all.shape[0]
    if t == 0:
        names = ", ".join(r.name for r in recordings)
        raise CalibrationError(f"no frame with every marker present in recordings {names}")
    # (T, n, 3) -> (3, T, n) -> (3T, n): x block, y block, z block.
    matrix = np.ascontiguousarray(disp_all.transpose(2, 0, 1).reshape(3 * t, n))
    return DisplacementMatrix(
        matrix_mm=matrix,
        n_frames_used=t,
        n_frames_dropped=dropped,
        sentence_names=tuple(r.name for r in recordings),
        frames_per_sentence=tuple(per_sentence),
    )


_RANGE_ITEM = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


def parse_sentence_range(
    text: str, *, n_sentences: int | None = None, keep_order: bool = False
) -> tuple[int, ...]:
    """Parse ``"1-30"``, ``"1-10,15,20-25"`` or ``"all"`` into 1-based sentence numbers.

    The one parser of sentence ranges: ``calibrate``, ``compare``, ``render``
    and ``stream-log`` all read their sentence options through it.

    Parameters
    ----------
    text : str
        Comma-separated numbers and inclusive ranges ``lo-hi``, or ``"all"``
        (every sentence of the session; needs ``n_sentences``).
    n_sentences : int, optional
        The session's sentence count: numbers beyond it are refused. None:
        no upper bound.
    keep_order : bool
        False (default): the numbers sorted ascending. True: in the order
        they are written (a replay plays ``"5,1-2"`` as 5, 1, 2). Either
        way a number appears once.

    Returns
    -------
    tuple of int
        Never empty.

    Raises
    ------
    SentenceRangeError
        Malformed text, a descending range, a zero, a number beyond
        ``n_sentences``, ``"all"`` without ``n_sentences``, or an empty result.

    Examples
    --------
    >>> parse_sentence_range("1-3,7")
    (1, 2, 3, 7)
    >>> parse_sentence_range("5,1-2", keep_order=True)
    (5, 1, 2)
    >>> parse_sentence_range("all", n_sentences=3)
    (1, 2, 3)
    """
    if text.strip().lower() == "all":
        if n_sentences is None:
            raise SentenceRangeError("sentence range 'all' needs the session's sentence count")
        if n_sentences < 1:
            raise SentenceRangeError("sentence range 'all' is empty: the session has no sentences")
        return tuple(range(1, n_sentences + 1))
    # A dict keeps the first-seen order and drops repeats.
    numbers: dict[int, None] = {}
    for part in text.split(","):
        if not part.strip():
            continue
        m = _RANGE_ITEM.match(part)
        if m is None:
            raise SentenceRangeError(
                f"sentence range {text!r}: cannot read {part.strip()!r} (use e.g. 1-30 or 1-10,12)"
            )
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if lo < 1:
            raise SentenceRangeError(f"sentence range {text!r}: sentence numbers start at 1")
        if hi < lo:
            raise SentenceRangeError(f"sentence range {text!r}: {lo}-{hi} is descending")
        if n_sentences is not None and hi > n_sentences:
            raise SentenceRangeError(
                f"sentence range {text!r}: {part.strip()} is outside 1..{n_sentences} "
                f"(the session has {n_sentences} sentences)"
            )
        numbers.update(dict.fromkeys(range(lo, hi + 1)))
    if not numbers:
        raise SentenceRangeError(f"sentence range {text!r} is empty")
    return tuple(numbers) if keep_order else tuple(sorted(numbers))


T = TypeVar("T")


def split_sentences(
    items: Sequence[T],
    train: str | Sequence[int] = DEFAULT_TRAIN_RANGE,
    heldout: str | Sequence[int] | None = DEFAULT_HELDOUT_RANGE,
    *,
    clip: bool = False,
) -> tuple[list[T], list[T], tuple[int, ...], tuple[int, ...]]:
    """Split a session's sentences into training and held-out sets.

    Parameters
    ----------
    items : sequence
        The session's sentences in sorted order; sentence number i is
        ``items[i - 1]``.
    train, heldout : str or sequence of int
        1-based sentence numbers or range text. ``heldout=None`` means none.
    clip : bool
        Drop numbers beyond the session instead of failing (used for the
        default 1-30 / 31-50 split on sessions shorter than 50 sentences).

    Returns
    -------
    train_items, heldout_items, train_numbers, heldout_numbers

    Raises
    ------
    SentenceRangeError
        Overlapping ranges, an empty range (after clipping), or numbers
        beyond the session when ``clip`` is false.
    """
    n = len(items)
    tr = parse_sentence_range(train) if isinstance(train, str) else tuple(sorted(set(train)))
    if heldout is None:
        ho: tuple[int, ...] = ()
    elif isinstance(heldout, str):
        ho = parse_sentence_range(heldout)
    else:
        ho = tuple(sorted(set(heldout)))
    both = sorted(set(tr) & set(ho))
    if both:
        raise SentenceRangeError(
            f"training and held-out sentences overlap at {_compact(both)}; they must be disjoint"
        )
    for label, nums in (("training", tr), ("held-out", ho)):
        if any(i < 1 for i in nums):
            raise SentenceRangeError(f"{label} sentence numbers start at 1")
        beyond = [i for i in nums if i > n]
        if beyond and not clip:
            raise SentenceRangeError(
                f"{label} sentences {_compact(beyond)} are beyond the session's {n} sentence(s)"
            )
    tr = tuple(i for i in tr if i <= n)
    ho = tuple(i for i in ho if i <= n)
    if not tr:
        raise SentenceRangeError(f"the training range is empty for a session of {n} sentence(s)")
    if heldout is not None and not ho and not clip:
        raise SentenceRangeError(f"the held-out range is empty for a session of {n} sentence(s)")
    return [items[i - 1] for i in tr], [items[i - 1] for i in ho], tr, ho


def _compact(nums: Sequence[int]) -> str:
    """``[1,2,3,7]`` -> ``"1-3,7"`` for messages."""
    out: list[str] = []
    s = sorted(nums)
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(f"{s[i]}-{s[j]}" if j > i else f"{s[i]}")
        i = j + 1
    return ",".join(out)


def describe_paths(paths: Sequence[Path | None]) -> str:
    """Short human text naming a few files, for messages."""
    names = [p.name for p in paths if p is not None]
    if len(names) > 4:
        return ", ".join(names[:3]) + f", ... ({len(names)} files)"
    return ", ".join(names)

"""A whole calibration's data, streamed: training and held-out Grams and the rest pose.

:func:`stream_session` is what ``facestream calibrate --stream`` runs instead
of loading every sentence into memory. It streams the training and the
held-out files once, through :func:`facestream.calibration.gram.stream_sentences`
(worker processes, file order), and keeps only

* one :class:`~facestream.calibration.gram.MomentSum` per set (3 n² + 3n
  doubles each),
* the opening frames of at most ``rest_files`` training files, from which the
  rest pose is taken (the median over them, as
  :func:`~facestream.calibration.recordings.estimate_rest_pose` takes it),
* one small :class:`StreamedFile` per file (name, path, frames, whether it
  was head-aligned).

So the memory is one file per worker plus a constant, whatever the corpus
size (the per-file records are a few hundred bytes). Sessions of up to
``rest_files`` training files get exactly the rest pose, and hence exactly
the model, of the in-memory path; beyond that the rest pose is the median
over the opening frames of ``rest_files`` files spread evenly over the
training set (the first and the last included), a deterministic sample.

Loading differs from :func:`~facestream.calibration.recordings.load_session`
in one way: each file is loaded on its own
(:func:`~facestream.calibration.recordings.load_recording`), so its head
shape and its gap model are its own rather than the session's. The session's
head-alignment decision is kept: with ``head_alignment="auto"``, when some
files needed alignment and others did not, the others are streamed again
aligned, so that one session never mixes two coordinate frames (their
moments are held apart until then, so nothing is subtracted).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.gram import MomentSum, StreamedGram, stream_sentences
from facestream.calibration.layout import Layout
from facestream.calibration.matrix import CalibrationError
from facestream.calibration.recordings import Recording, estimate_rest_pose
from facestream.calibration.rest_pose import session_frame_mean_mm
from numpy.typing import NDArray

__all__ = ["REST_FILES", "StreamedFile", "StreamedSession", "rest_sample", "stream_session"]

#: Training files whose opening frames the streamed rest pose is taken from, at most.
REST_FILES = 64


@dataclass(frozen=True)
class StreamedFile:
    """What is kept of one streamed file.

    Parameters
    ----------
    name : str
    path : Path
    n_frames_used, n_frames_dropped : int
    head_aligned : bool
        Moved into head coordinates by the loader.
    head_means_mm : tuple of (str, (float, float, float))
        Each head marker's mean over the file's complete frames (empty when
        not aligned): what places the rest pose (``frame_mean_mm`` of
        :func:`~facestream.calibration.recordings.estimate_rest_pose`).
    """

    name: str
    path: Path
    n_frames_used: int
    n_frames_dropped: int
    head_aligned: bool
    head_means_mm: tuple[tuple[str, tuple[float, float, float]], ...] = ()


@dataclass(frozen=True, eq=False)
class StreamedSession:
    """The training and held-out Grams and the rest pose, without A.

    Parameters
    ----------
    train : StreamedGram
    heldout : StreamedGram or None
        None without held-out files.
    rest_positions_mm : ndarray, shape (n, 3)
    rest_files : tuple of str
        Names of the training files the rest pose was taken from.
    train_files, heldout_files : tuple of StreamedFile
    realigned_files : int
        Files streamed a second time to follow the session's head-alignment
        decision.
    rest_note : str
        How the rest pose was taken (``notes`` of
        :func:`~facestream.calibration.recordings.estimate_rest_pose`).
    """

    train: StreamedGram
    heldout: StreamedGram | None
    rest_positions_mm: NDArray[np.float64]
    rest_files: tuple[str, ...]
    train_files: tuple[StreamedFile, ...]
    heldout_files: tuple[StreamedFile, ...]
    realigned_files: int
    rest_note: str = ""


def rest_sample(n_files: int, rest_files: int = REST_FILES) -> list[int]:
    """Positions of the files the rest pose is taken from: all, or ``rest_files`` spread evenly.

    Examples
    --------
    >>> rest_sample(5, 8)
    [0, 1, 2, 3, 4]
    >>> rest_sample(100, 5)
    [0, 25, 50, 74, 99]
    """
    if n_files <= rest_files:
        return list(range(n_files))
    return sorted({int(round(x)) for x in np.linspace(0, n_files - 1, rest_files)})


class _Pass:
    """One streaming pass over some files: moments by alignment state, heads, records."""

    def __init__(self, n_markers: int) -> None:
        self.sums = {True: MomentSum(n_markers), False: MomentSum(n_markers)}
        self.files: list[StreamedFile] = []
        self.heads: dict[int, Recording] = {}


def _stream(
    paths: Sequence[Path],
    layout: Layout,
    load_kwargs: Mapping[str, Any],
    rest_from: set[int],
    stream_kw: Mapping[str, Any],
) -> _Pass:
    out = _Pass(layout.n_markers)
    loads = stream_sentences(paths, layout, load_kwargs=load_kwargs, rest_from=rest_from,
                             **stream_kw)
    for i, s in enumerate(loads):
        aligned = bool(s.head.report.head_markers)
        out.sums[aligned].add(s.moments)
        m = s.moments
        head_means = tuple(
            (h, (float(x), float(y), float(z)))
            for h in s.head.report.head_markers
            for x, y, z in [m.mean_mm[:, layout.index_of_name(h)]]
        )
        out.files.append(StreamedFile(m.name, Path(paths[i]), m.n_frames_used,
                                      m.n_frames_dropped, aligned, head_means))
        if i in rest_from:
            out.heads[i] = s.head
    return out


def stream_session(
    train_paths: Sequence[str | Path],
    heldout_paths: Sequence[str | Path],
    layout: Layout,
    *,
    load_kwargs: Mapping[str, Any] | None = None,
    rest_frame_range: tuple[int, int] | None = None,
    quiet_ms: float = 250.0,
    rest_register: bool = True,
    rest_files: int = REST_FILES,
    max_workers: int | None = None,
    window: int | None = None,
) -> StreamedSession:
    """Stream a calibration's files into Grams and a rest pose (see the module docstring).

    Parameters
    ----------
    train_paths, heldout_paths : sequence of str or Path
        Training and held-out sentence files, in sentence order (held-out may be empty).
    layout : Layout
    load_kwargs : mapping, optional
        Passed to :func:`~facestream.calibration.recordings.load_recording`.
    rest_frame_range : (start, stop), optional
        Rest frames of each file (default: its first ``quiet_ms``).
    quiet_ms : float
    rest_register : bool
        ``register`` of :func:`~facestream.calibration.recordings.estimate_rest_pose`.
    rest_files : int
        Training files the rest pose is taken from, at most (default
        :data:`REST_FILES`).
    max_workers, window : int, optional
        As for :func:`~facestream.calibration.gram.stream_sentences`.

    Returns
    -------
    StreamedSession

    Raises
    ------
    RecordingError
        The first file, in order, that cannot be loaded, or no valid rest sample.
    CalibrationError
        No complete training frame.
    """
    if not train_paths:
        raise CalibrationError("stream_session: no training files")
    kw = dict(load_kwargs or {})
    stream_kw: dict[str, Any] = {"rest_frame_range": rest_frame_range, "quiet_ms": quiet_ms,
                                 "max_workers": max_workers, "window": window}
    train = [Path(p) for p in train_paths]
    held = [Path(p) for p in heldout_paths]
    picks = set(rest_sample(len(train), max(1, int(rest_files))))
    passes = [_stream(train, layout, kw, picks, stream_kw)]
    if held:
        passes.append(_stream(held, layout, kw, set(), stream_kw))
    realigned = 0
    files = [f for p in passes for f in p.files]
    mixed = any(f.head_aligned for f in files) and not all(f.head_aligned for f in files)
    if kw.get("head_alignment") == "auto" and mixed:
        # The session's rule (load_session): aligned when any file needs it, then all are.
        again = kw | {"head_alignment": "always"}
        for p, paths in zip(passes, (train, held), strict=False):
            redo = [i for i, f in enumerate(p.files) if not f.head_aligned]
            if not redo:
                continue
            sub = _stream([paths[i] for i in redo], layout, again,
                          {j for j, i in enumerate(redo) if i in p.heads}, stream_kw)
            realigned += len(redo)
            p.sums[False] = _merged(sub, layout.n_markers)
            for j, i in enumerate(redo):
                p.files[i] = sub.files[j]
                if i in p.heads:
                    p.heads[i] = sub.heads[j]
    heads = [passes[0].heads[i] for i in sorted(passes[0].heads)]
    rest_kw = {"frame_range": rest_frame_range} if rest_frame_range else {"quiet_ms": quiet_ms}
    notes: list[str] = []
    rest = np.asarray(
        estimate_rest_pose(heads, frame_mean_mm=_head_frame_mean(passes[0].files, layout),
                           register=rest_register, notes=notes, **rest_kw),
        dtype=np.float64,
    )
    grams = [_in_file_order(_merged(p, layout.n_markers).gram(rest), p.files) for p in passes]
    return StreamedSession(
        train=grams[0],
        heldout=grams[1] if held else None,
        rest_positions_mm=rest,
        rest_files=tuple(h.name for h in heads),
        train_files=tuple(passes[0].files),
        heldout_files=tuple(passes[1].files) if held else (),
        realigned_files=realigned,
        rest_note=" ".join(notes),
    )


def _head_frame_mean(files: Sequence[StreamedFile], layout: Layout) -> NDArray[np.float64]:
    """Head markers' means over all files' complete frames, (n, 3), NaN for other markers.

    The same sums in the same order as the in-memory path's
    :func:`~facestream.calibration.rest_pose.session_frame_mean_mm`.
    """
    out = np.full((layout.n_markers, 3), np.nan)
    per_file = [dict(f.head_means_mm) for f in files]
    names = set(per_file[0]).intersection(*per_file[1:]) if per_file else set()
    for h in names:
        column = ((f.n_frames_used, np.asarray(d[h]).reshape(3, 1))
                  for f, d in zip(files, per_file, strict=True))
        if any(f.n_frames_used for f in files):
            out[layout.index_of_name(h)] = session_frame_mean_mm(column)[0]
    return out


def _in_file_order(g: StreamedGram, files: Sequence[StreamedFile]) -> StreamedGram:
    """The Gram with its sentence names and frame counts in file order (merging may regroup)."""
    return replace(g, sentence_names=tuple(f.name for f in files),
                   frames_per_sentence=tuple(f.n_frames_used for f in files))


def _merged(p: _Pass, n_markers: int) -> MomentSum:
    """The pass's moments in one sum: the aligned files' first, then the others (fixed order)."""
    out = MomentSum(n_markers)
    out.merge(p.sums[True])
    out.merge(p.sums[False])
    return out

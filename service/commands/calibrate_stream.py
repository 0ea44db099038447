"""``facestream calibrate --stream``: the training data as Grams, never as recordings.

``calibrate`` normally loads every sentence into memory (the session's
loader decisions need all files at once). With ``--stream`` the files are
loaded in worker processes one at a time and reduced to AᵀA there
(:func:`facestream.calibration.gram_session.stream_session`), so memory stays
at one file per worker whatever the corpus size; the fit, the error-vs-k
curve, the mesh and the model file are the same code on the Grams.
docs/calibration.md says how the loading differs (each file's own head
shape and gap model; the session's alignment decision is kept).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facestream.service.commands._conventions import CommandError
from facestream.service.commands._loader_options import LoaderOptions

__all__ = ["StreamedTraining", "sentence_groups", "stream_training"]


def sentence_groups(paths: Sequence[str]) -> list[list[Path]]:
    """The sentence files of the command line, grouped by session, in sentence order.

    One folder is one session (its files in natural order); loose files form
    one session after the folders, in the order given.
    """
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import sentence_files

    missing = [p for p in paths if not Path(p).exists()]
    if missing:
        raise CommandError(f"no such file or folder: {', '.join(missing)}")
    groups = []
    for p in paths:
        if Path(p).is_dir():
            files = sentence_files(p)
            if not files:
                raise CommandError(f"{p}: no .c3d or .trc files in this folder")
            groups.append(files)
    loose = [Path(p) for p in paths if not Path(p).is_dir()]
    if loose:
        groups.append(loose)
    return groups


@dataclass(frozen=True, eq=False)
class StreamedTraining:
    """What ``calibrate`` fits and reports, from the streamed files."""

    train: Any  # StreamedGram
    heldout: Any  # StreamedGram or None
    rest_positions_mm: Any
    train_numbers: tuple[int, ...]
    heldout_numbers: tuple[int, ...]
    train_files: tuple[Any, ...]  # StreamedFile: name, path (for file_provenance)
    heldout_files: tuple[Any, ...]
    head_aligned_files: int
    realigned_files: int
    rest_files: tuple[str, ...]
    rest_note: str


def stream_training(
    train: Sequence[Path],
    heldout: Sequence[Path],
    train_numbers: tuple[int, ...],
    heldout_numbers: tuple[int, ...],
    opts: LoaderOptions,
) -> StreamedTraining:
    """Stream the training and held-out files (split by sentence number) into Grams."""
    # Lazy: gram_session imports recordings and scipy (~0.4 s), which --help must not pay.
    from facestream.calibration.gram_session import stream_session

    if opts.gap_fill == "model":
        # Measured on session a (50 files): 26 s streamed against 4.2 s in memory,
        # nearly all of it the per-file gap-model fits (about 0.56 s a file).
        print("note: --stream fits a gap model per file (seconds each); --gap-fill spline "
              "is much faster on large corpora")
    s = stream_session(
        train, heldout, opts.layout, load_kwargs=opts.load_kwargs(),
        rest_frame_range=opts.rest_frame_range, rest_register=opts.rest_register,
    )
    every = (*s.train_files, *s.heldout_files)
    return StreamedTraining(
        train=s.train,
        heldout=s.heldout,
        rest_positions_mm=s.rest_positions_mm,
        train_numbers=tuple(train_numbers),
        heldout_numbers=tuple(heldout_numbers),
        train_files=s.train_files,
        heldout_files=s.heldout_files,
        head_aligned_files=sum(1 for f in every if f.head_aligned),
        realigned_files=s.realigned_files,
        rest_files=s.rest_files,
        rest_note=s.rest_note,
    )

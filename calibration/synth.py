"""A synthetic talker: speech-like facial marker motion, deterministic from a seed.

The recordings of Lucero & Munhall are not public, so the project makes its
own default data. The face is driven by a small set of *sources*, each a
physiologically motivated action (a muscle or a synergy) with a smooth,
spatially localised field over the skin, and each with a speech-like time
course. ``docs/synthetic-talker.md`` describes the model in full; in brief:

Space.
    Every linear source ``s`` has a field ``F_s`` (n_markers, 3) in mm per
    unit activation: a direction per marker times a compactly supported
    Wendland falloff ``(1 - r/R)^4 (4 r/R + 1)`` of the 3D distance ``r`` from
    the source's centre on the face (at facial scales the straight distance
    is a fair stand-in for the geodesic one). The jaw is not a field: lower
    face markers rotate about the condyle axis (the x axis through
    ``(±50, -20, 20)`` mm) by ``w_m · θ(t)``, so the jaw's effect is not linear
    in the markers. The mouth is a discontinuity: sources of the upper lip
    are masked to markers on or above the lip line, sources of the lower lip
    (and the jaw) to markers on or below it; only the two lip corners, which
    lie on the line, receive both. Head-fixed markers (forehead, temples,
    nose bridge) get no facial motion.

Time.
    Each sentence is a short rest followed by 1.5–3.5 s of speech. Syllables
    come at 4–6 Hz; each syllable draws a consonant and a vowel, whose
    articulatory targets (jaw angle, lip rounding, spreading, raising,
    depression...) form a step sequence. Steps pass through a critically
    damped second-order system (two identical one-pole filters), which gives
    the smooth, coarticulated trajectories of real articulators. A prosodic
    envelope (onset rise, declination, per-syllable stress, one nuclear
    accent) scales the speech targets. Blinks are independent Poisson events
    per eye at 10–20 per minute, 150 ms each. Brows rise on some accents,
    partly coupled left/right. Marker noise is white, 0.15 mm per coordinate.

Sessions.
    ``make_talker(seed)`` fixes the anatomy (rest positions, field centres and
    gains). Sessions ``a`` and ``b`` share it and draw their time courses
    from independent generators seeded by ``(seed, crc32(session name))``:
    the same talker, independent realisations, like S2a and S2b.

Options.
    Occlusion gaps (NaN runs, short ones fillable and a few long ones), and
    rigid head motion (data in lab coordinates; the head-fixed markers are
    listed in the manifest).

Recordings (generator 2.0).
    ``write_sessions(..., recorded=True)`` (what ``facestream synth`` and the
    default data use) records every session as a lab would
    (:mod:`facestream.calibration.synth_recording`): the first session with
    the talker's own placement, every later one a real second recording
    (markers re-attached 1-3 mm away, face scale ±5 %, speaking rate ±30 %);
    each with its own noise level (0.1-0.3 mm), head motion of 2-4 degrees
    and 2-5 mm in a lab frame, and occlusion gaps of 5-40 frames. The ground
    truth in head coordinates is written beside the manifest as
    ``truth.npz`` (:func:`read_truth`). Without ``recorded`` the sessions are
    generator 1's: the talker's placement, 0.18 mm noise, head coordinates.

Modules.
    This module is the public entry: :func:`generate_session`,
    :func:`write_session`, :func:`write_sessions`, the manifest and
    :data:`GENERATOR_VERSION`; the names of the parts stay importable from
    here. The sources and their fields are in
    :mod:`facestream.calibration.synth_sources`, the talker's anatomy
    (:func:`make_talker`, :class:`Talker`) in
    :mod:`facestream.calibration.synth_anatomy`, the time courses of a
    sentence in :mod:`facestream.calibration.synth_sentences`.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import atomic_write_bytes, write_c3d
from facestream.calibration.layout import Layout
from facestream.calibration.synth_anatomy import HEAD_FIXED_NAMES, RATE_HZ, Talker, make_talker
from facestream.calibration.synth_anatomy import LIP_LINE_TOL_MM as LIP_LINE_TOL_MM
from facestream.calibration.synth_anatomy import LIP_LINE_Y_MM as LIP_LINE_Y_MM
from facestream.calibration.synth_recording import (
    RecordingConditions,
    SentenceTruth,
    draw_conditions,
    read_truth,
    recorded_talker,
    write_truth,
)
from facestream.calibration.synth_sentences import NOISE_MM as NOISE_MM
from facestream.calibration.synth_sentences import Sentence, generate_sentence
from facestream.calibration.synth_sources import CONDYLE_YZ_MM as CONDYLE_YZ_MM
from facestream.calibration.synth_sources import JAW_CARRY_SPAN_MM as JAW_CARRY_SPAN_MM
from facestream.calibration.synth_sources import JAW_CARRY_TOP_Y_MM as JAW_CARRY_TOP_Y_MM
from facestream.calibration.synth_sources import JAW_CHIN_ATTENUATION as JAW_CHIN_ATTENUATION
from facestream.calibration.synth_sources import (
    JAW_LATERAL_ATTENUATION as JAW_LATERAL_ATTENUATION,
)
from facestream.calibration.synth_sources import LOWER_LIP_Y_MM as LOWER_LIP_Y_MM
from facestream.calibration.synth_sources import SOURCE_NAMES as SOURCE_NAMES
from facestream.calibration.synth_sources import TISSUE_LAG_HZ as TISSUE_LAG_HZ
from facestream.calibration.synth_sources import TISSUE_LAG_RIM as TISSUE_LAG_RIM
from facestream.calibration.synth_sources import Source

__all__ = [
    "GENERATOR_VERSION",
    "RATE_HZ",
    "HEAD_FIXED_NAMES",
    "Source",
    "Talker",
    "Sentence",
    "Session",
    "RecordingConditions",
    "SentenceTruth",
    "TRUTH_FILE",
    "make_talker",
    "read_truth",
    "generate_session",
    "write_session",
    "write_sessions",
    "session_conditions",
]

GENERATOR_VERSION = "2.0.0"
#: The ground-truth side file of a recorded session (:func:`read_truth`).
TRUTH_FILE = "truth.npz"


@dataclass(frozen=True, eq=False)
class Session:
    """A generated session: the talker, its sentences and the session seed.

    ``talker`` is the session's: for a re-attached recording, the markers sit
    where they were re-attached. ``conditions`` is None for generator 1's
    ideal sessions.
    """

    name: str
    talker: Talker
    sentences: tuple[Sentence, ...]
    session_seed: tuple[int, int]
    options: dict[str, object]
    conditions: RecordingConditions | None = None


def _session_rng(seed: int, session: str) -> tuple[np.random.Generator, tuple[int, int]]:
    words = (int(seed), zlib.crc32(session.encode("utf-8")))
    return np.random.default_rng(list(words)), words


def generate_session(
    talker: Talker,
    session: str = "a",
    *,
    n_sentences: int = 50,
    rate_hz: float = RATE_HZ,
    occlusions: bool = False,
    head_motion: bool = False,
    conditions: RecordingConditions | None = None,
) -> Session:
    """Generate one session's sentences in memory.

    Parameters
    ----------
    talker : Talker
    session : str
        Session name; its CRC32 and the talker's seed seed the time courses.
    n_sentences : int
    rate_hz : float
    occlusions, head_motion : bool
        Generator 1's options (ignored with ``conditions``).
    conditions : RecordingConditions, optional
        Record the session as a lab would (:func:`session_conditions`); the
        talker is then re-attached as the conditions say.

    Returns
    -------
    Session
    """
    if n_sentences < 1:
        raise ValueError("n_sentences must be at least 1")
    ses_talker = talker if conditions is None else recorded_talker(talker, conditions)
    sentences = tuple(
        _iter_sentences(
            ses_talker, session, n_sentences, rate_hz, occlusions, head_motion, conditions
        )
    )
    return Session(
        session,
        ses_talker,
        sentences,
        _session_rng(talker.seed, session)[1],
        _options(occlusions, head_motion, rate_hz, conditions),
        conditions,
    )


def session_conditions(talker: Talker, session: str, *, reattach: bool) -> RecordingConditions:
    """A session's recording conditions, drawn from ``(seed, crc32(session), 2)``.

    Parameters
    ----------
    talker : Talker
    session : str
    reattach : bool
        A second recording (markers re-attached, scale and rate changed);
        :func:`write_sessions` re-attaches every session after the first.
    """
    words = [int(talker.seed), zlib.crc32(session.encode("utf-8")), 2]
    return draw_conditions(np.random.default_rng(words), talker.layout.n_markers, reattach=reattach)


def _options(
    occlusions: bool, head_motion: bool, rate_hz: float, cond: RecordingConditions | None
) -> dict[str, object]:
    if cond is not None:
        occlusions, head_motion = cond.occlusions, True
    return {
        "occlusions": occlusions,
        "head_motion": head_motion,
        "rate_hz": rate_hz,
        "recorded": cond is not None,
    }


def _iter_sentences(
    talker: Talker,
    session: str,
    n_sentences: int,
    rate_hz: float,
    occlusions: bool,
    head_motion: bool,
    conditions: RecordingConditions | None,
) -> Iterator[Sentence]:
    rng, _ = _session_rng(talker.seed, session)
    # Blink rate is a trait of the session (alertness), within 10-20 per minute.
    lo = rng.uniform(10.0, 16.0)
    blink_range = (lo, lo + 4.0)
    for i in range(n_sentences):
        yield generate_sentence(
            talker,
            rng,
            i + 1,
            rate_hz=rate_hz,
            blink_rate_per_min=blink_range,
            occlusions=occlusions,
            head_motion=head_motion,
            conditions=conditions,
        )


def _r4(values: object) -> object:
    """Arrays as nested lists rounded to 0.1 µm, for JSON."""
    out: object = np.round(np.asarray(values, dtype=float), 4).tolist()
    return out


def _manifest(
    session: Session, master_seed: int, sentences: Sequence[Sentence]
) -> dict[str, object]:
    t = session.talker
    lay = t.layout
    cond = session.conditions
    scale = 1.0 if cond is None else cond.scale
    recording: dict[str, object] = (
        {"mode": "ideal"}
        if cond is None
        else {"mode": "lab", **cond.describe(), "truth_file": TRUTH_FILE}
    )
    return {
        "generator": "facestream.calibration.synth",
        "generator_version": GENERATOR_VERSION,
        "seed": master_seed,
        "session": session.name,
        "session_seed": list(session.session_seed),
        "rate_hz": session.options["rate_hz"],
        "units": "mm",
        "coordinates": "lab" if session.options["head_motion"] else "head",
        "noise_mm": NOISE_MM if cond is None else round(cond.noise_mm, 4),
        "recording": recording,
        "layout": lay.name,
        "marker_names": list(lay.names),
        "marker_ids": list(lay.ids),
        "head_fixed_markers": [nm for nm, h in zip(lay.names, t.head_fixed, strict=True) if h],
        "lip_line": {
            "y_mm": LIP_LINE_Y_MM,
            "upper": [
                nm
                for nm, u, lo in zip(lay.names, t.upper_mask, t.lower_mask, strict=True)
                if u and not lo
            ],
            "lower": [
                nm
                for nm, u, lo in zip(lay.names, t.upper_mask, t.lower_mask, strict=True)
                if lo and not u
            ],
            "shared": [
                nm
                for nm, u, lo in zip(lay.names, t.upper_mask, t.lower_mask, strict=True)
                if lo and u
            ],
        },
        "condyle_axis": {
            "direction": [1.0, 0.0, 0.0],
            "y_mm": CONDYLE_YZ_MM[0],
            "z_mm": CONDYLE_YZ_MM[1],
        },
        "rest_positions_mm": _r4(t.rest_positions_mm * scale),
        "sources": [
            {
                "name": s.name,
                "kind": s.kind,
                "side": s.side,
                "description": s.description,
                "activation_unit": "deg" if s.kind == "rotation" else "1",
                "weights": _r4(s.weights),
                "field_mm": _r4(s.field_mm),
            }
            for s in t.sources
        ],
        "options": dict(session.options),
        "sentence_durations_s": [round(s.rest_s + s.speech_s, 4) for s in sentences],
        "sentences": [{"file": f"{s.name}.c3d", **s.info} for s in sentences],
    }


def write_session(
    session: Session,
    folder: str | Path,
    *,
    master_seed: int,
    sentences: Iterable[Sentence] | None = None,
) -> list[Path]:
    """Write ``sNN.c3d`` files, ``manifest.json`` (and ``truth.npz``) into ``folder``.

    Each file is written atomically. ``sentences`` (default:
    ``session.sentences``) may be a lazy iterator, so that a long corpus is
    written sentence by sentence without holding it in memory.

    Returns
    -------
    list of Path
        The files written, sentence files first, then the manifest, then the
        truth file of a recorded session.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rate = float(session.options["rate_hz"])  # type: ignore[arg-type]
    written = []
    kept: list[Sentence] = []
    truths: dict[str, SentenceTruth] = {}
    for s in session.sentences if sentences is None else sentences:
        p = out / f"{s.name}.c3d"
        write_c3d(p, session.talker.layout.names, s.positions_mm, rate, units="mm")
        written.append(p)
        if s.truth is not None:
            truths[s.name] = s.truth
        # The manifest needs the timing and info only: drop the arrays.
        kept.append(Sentence(s.name, _EMPTY, _EMPTY, s.rest_s, s.speech_s, s.info))
    man = out / "manifest.json"
    atomic_write_bytes(
        man, (json.dumps(_manifest(session, master_seed, kept), indent=1) + "\n").encode()
    )
    written.append(man)
    if truths:
        write_truth(out / TRUTH_FILE, truths)
        written.append(out / TRUTH_FILE)
    return written


_EMPTY = np.zeros((0, 0, 3))


def write_sessions(
    out: str | Path,
    *,
    seed: int = 0,
    sessions: Sequence[str] = ("a", "b"),
    n_sentences: int = 50,
    occlusions: bool = False,
    head_motion: bool = False,
    layout: Layout | None = None,
    recorded: bool = False,
) -> dict[str, list[Path]]:
    """Generate and write sessions of one talker under ``out/<session>/``.

    Parameters
    ----------
    out : str or Path
    seed : int
        Master seed (anatomy and, with the session name, the time courses).
    sessions : sequence of str
    n_sentences : int
    occlusions, head_motion : bool
        Generator 1's options (ignored when ``recorded``).
    layout : Layout, optional
    recorded : bool
        Generator 2.0: record each session as a lab would
        (:func:`session_conditions`; every session after the first is a
        re-attached second recording) and write ``truth.npz``.

    Returns
    -------
    dict
        Session name -> files written.
    """
    talker = make_talker(layout, seed=seed)
    result: dict[str, list[Path]] = {}
    for i, name in enumerate(sessions):
        cond = session_conditions(talker, name, reattach=i > 0) if recorded else None
        ses_talker = talker if cond is None else recorded_talker(talker, cond)
        shell = Session(
            name,
            ses_talker,
            (),
            _session_rng(seed, name)[1],
            _options(occlusions, head_motion, RATE_HZ, cond),
            cond,
        )
        lazy = _iter_sentences(
            ses_talker, name, n_sentences, RATE_HZ, occlusions, head_motion, cond
        )
        result[name] = write_session(shell, Path(out) / name, master_seed=seed, sentences=lazy)
    return result

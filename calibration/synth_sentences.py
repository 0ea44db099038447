"""The synthetic talker's sentences: speech-like time courses of every source.

Each sentence is a short rest followed by 1.5–3.5 s of speech. Syllables come
at 4–6 Hz; each draws a consonant and a vowel whose articulatory targets (jaw
angle, lip rounding, spreading, raising, depression...) form a step sequence,
smoothed by :func:`facestream.calibration.synth_anatomy.critically_damped` into
coarticulated trajectories and scaled by a prosodic envelope. Brows rise on
some accents, cheeks follow lip spreading, blinks are Poisson events per eye.
The activations drive the talker's sources; white marker noise of
:data:`NOISE_MM`, optional rigid head motion and optional occlusion gaps
(NaN runs) then give what a sentence file holds.

:func:`generate_sentence` makes one :class:`Sentence` from a session's
generator; :func:`facestream.calibration.synth.generate_session` draws a
session of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from facestream.calibration.synth_anatomy import Talker, critically_damped
from facestream.calibration.synth_recording import (
    RecordingConditions,
    SentenceTruth,
    record_sentence,
)
from facestream.calibration.synth_sources import SOURCE_NAMES
from numpy.typing import NDArray

__all__ = ["NOISE_MM", "Sentence", "generate_sentence"]

NOISE_MM = 0.18

# Vowel targets (the speech sources, in SOURCE_NAMES order after the jaw):
# jaw deg, protrusion, spread (both corners), upper-lip raise, lower-lip
# depression, mentalis.
_VOWELS = {
    "a": (6.0, 0.0, 0.3, 0.4, 0.8, 0.0),
    "e": (4.0, 0.0, 0.7, 0.3, 0.4, 0.0),
    "i": (2.2, -0.2, 1.0, 0.2, 0.1, 0.1),
    "o": (4.5, 0.7, -0.3, 0.1, 0.3, 0.0),
    "u": (2.2, 1.0, -0.6, 0.0, 0.0, 0.2),
    "schwa": (2.8, 0.1, 0.1, 0.1, 0.2, 0.0),
}
_CONSONANTS = {
    "bilabial": (1.1, 0.1, 0.0, -0.6, -0.9, 0.5),
    "labiodental": (1.4, -0.1, 0.1, 0.3, -0.6, 0.3),
    "alveolar": (1.7, 0.0, 0.2, 0.1, 0.1, 0.0),
    "velar": (2.2, 0.0, 0.0, 0.0, 0.2, 0.0),
    "postalveolar": (1.7, 0.8, -0.2, 0.2, 0.1, 0.0),
}
# Cheek bulge from intraoral pressure during the consonant closure.
_PUFF = {"bilabial": 1.0, "labiodental": 0.5, "alveolar": 0.3, "velar": 0.4, "postalveolar": 0.2}
_SPEECH = ("jaw", "lip_protrusion", "spread", "upper_lip_raise", "lower_lip_depress", "mentalis")


def _blink_shape(t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lid closure 0..1 over a 150 ms blink: fast close (60 ms), slower opening."""
    close, total = 0.06, 0.15
    y = np.zeros_like(t_s)
    a = (t_s >= 0) & (t_s < close)
    y[a] = np.sin(0.5 * np.pi * t_s[a] / close) ** 2
    b = (t_s >= close) & (t_s < total)
    y[b] = np.cos(0.5 * np.pi * (t_s[b] - close) / (total - close)) ** 2
    return y


@dataclass(frozen=True, eq=False)
class Sentence:
    """One generated sentence.

    Parameters
    ----------
    name : str
        ``"s01"``...
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        What the file holds: rest + motion + noise (+ head motion, NaN gaps).
    activations : ndarray, shape (n_frames, n_sources)
        Source time courses (jaw in degrees).
    rest_s, speech_s : float
        Durations of the opening rest and of the speech, s.
    info : dict
        Ground truth for the manifest (syllables, blinks, gaps, head motion).
    truth : SentenceTruth or None
        Recorded sentences (generator 2.0 conditions): the true pose and the
        blanked samples, head coordinates.
    """

    name: str
    positions_mm: NDArray[np.float64]
    activations: NDArray[np.float64]
    rest_s: float
    speech_s: float
    info: dict[str, object] = field(default_factory=dict)
    truth: SentenceTruth | None = None


def _speech_targets(
    rng: np.random.Generator, n_frames: int, rest_n: int, rate_hz: float, rate_factor: float
) -> tuple[NDArray[np.float64], dict[str, object]]:
    """Step targets (n_frames, 7) for jaw, protrusion, spread L/R, ULR, LLD, mentalis."""
    targets = np.zeros((n_frames, 8))
    syl_rate = rng.uniform(4.0, 6.0) * rate_factor
    t = rest_n
    speech_n = n_frames - rest_n
    syllables: list[dict[str, object]] = []
    vowels = list(_VOWELS)
    consonants = list(_CONSONANTS)
    n_syll_est = max(1, int(round(speech_n / rate_hz * syl_rate)))
    accent = int(rng.integers(0, n_syll_est))
    k = 0
    # Release at the end of the sentence: the last 120 ms go back to rest.
    end_speech = n_frames - int(0.12 * rate_hz)
    while t < end_speech:
        dur = max(8, int(round(rate_hz / syl_rate * rng.uniform(0.8, 1.2))))
        split = t + int(round(dur * rng.uniform(0.3, 0.45)))
        v = vowels[int(rng.integers(len(vowels)))]
        c = consonants[int(rng.integers(len(consonants)))]
        pos_frac = (t - rest_n) / max(speech_n, 1)
        stress = rng.uniform(0.6, 1.15) * (1.0 - 0.3 * pos_frac) * (1.35 if k == accent else 1.0)
        asym = rng.normal(0.0, 0.12)
        for lo, hi, tgt, scale in (
            (t, split, _CONSONANTS[c], 0.8 + 0.2 * stress),
            (split, t + dur, _VOWELS[v], stress),
        ):
            hi = min(hi, end_speech)
            if hi <= lo:
                continue
            jaw, prot, spread, ulr, lld, ment = tgt
            jitter = rng.normal(1.0, 0.12, size=6)
            puff = _PUFF.get(c, 0.1) if lo == t else 0.0
            vals = np.array(
                [jaw, prot, spread * (1 + asym), spread * (1 - asym), ulr, lld, ment, puff]
            )
            vals *= scale * np.concatenate([jitter[:3], jitter[2:], [rng.uniform(0.5, 1.5)]])
            targets[lo:hi] = vals
        syllables.append(
            {
                "onset_s": round(t / rate_hz, 4),
                "consonant": c,
                "vowel": v,
                "stress": round(float(stress), 3),
            }
        )
        t += dur
        k += 1
    return targets, {
        "syllable_rate_hz": round(float(syl_rate), 3),
        "syllables": syllables,
        "accent": accent,
    }


def generate_sentence(
    talker: Talker,
    rng: np.random.Generator,
    index: int,
    *,
    rate_hz: float,
    blink_rate_per_min: tuple[float, float],
    occlusions: bool,
    head_motion: bool,
    conditions: RecordingConditions | None = None,
) -> Sentence:
    """Generate one sentence: rest, speech, noise and the optional extras.

    Parameters
    ----------
    talker : Talker
    rng : numpy.random.Generator
        The session's generator; sentences of a session draw from it in turn.
    index : int
        Sentence number, 1-based (the name is ``f"s{index:02d}"``).
    rate_hz : float
        Sample rate, Hz.
    blink_rate_per_min : (float, float)
        Range of each eye's blink rate, blinks per minute.
    occlusions, head_motion : bool
        Blank a few marker runs (NaN); move the head rigidly in the lab.
        Ignored with ``conditions``.
    conditions : RecordingConditions, optional
        Record the sentence as a lab would (generator 2.0,
        :func:`facestream.calibration.synth_recording.record_sentence`):
        speaking rate, face scale, the session's noise, head motion in a lab
        frame and occlusions; the sentence then carries its ``truth``.

    Returns
    -------
    Sentence
    """
    rest_s = float(rng.uniform(0.3, 0.5))
    speech_s = float(rng.uniform(1.5, 3.5))
    rest_n = int(round(rest_s * rate_hz))
    n_frames = rest_n + int(round(speech_s * rate_hz))
    names = SOURCE_NAMES
    col = {nm: i for i, nm in enumerate(names)}
    act = np.zeros((n_frames, len(names)))

    rate_factor = 1.0 if conditions is None else conditions.rate_factor
    targets, syl_info = _speech_targets(rng, n_frames, rest_n, rate_hz, rate_factor)
    # Articulator bandwidths (Hz): the jaw is the heaviest, the lips faster.
    freqs = np.array([5.5, 7.0, 7.0, 7.0, 7.5, 7.5, 6.0, 6.0]) * rng.uniform(0.9, 1.1, size=8)
    smooth = critically_damped(targets, freqs, rate_hz)
    for j, nm in enumerate(
        (
            "jaw",
            "lip_protrusion",
            "spread_left",
            "spread_right",
            "upper_lip_raise",
            "lower_lip_depress",
            "mentalis",
            "cheek_puff",
        )
    ):
        act[:, col[nm]] = smooth[:, j]

    t_s = np.arange(n_frames) / rate_hz
    # Brows: accent-linked raises (common drive) plus independent slow drift.
    common = np.zeros(n_frames)
    brow_events = []
    for syl in syl_info["syllables"]:  # type: ignore[attr-defined]
        if syl["stress"] > 0.95 and rng.random() < 0.5:
            on = float(syl["onset_s"])
            common += rng.uniform(0.4, 1.0) * np.exp(-0.5 * ((t_s - on - 0.12) / 0.12) ** 2)
            brow_events.append(round(on, 3))
    speaking = (t_s >= rest_s).astype(float)
    env = critically_damped(speaking[:, None], np.array([1.5]), rate_hz)[:, 0]
    for nm in ("brow_left", "brow_right"):
        drift = critically_damped(rng.normal(0, 1, size=(n_frames, 1)), np.array([0.6]), rate_hz)[
            :, 0
        ]
        indep = np.zeros(n_frames)
        for _ in range(int(rng.poisson(0.6 * speech_s))):
            on = rng.uniform(rest_s, rest_s + speech_s)
            indep += rng.uniform(0.3, 0.8) * np.exp(-0.5 * ((t_s - on) / 0.15) ** 2)
        # The speaking envelope keeps the opening rest exactly still.
        act[:, col[nm]] = (0.65 * common + 0.35 * indep + 2.0 * drift) * env
    # Cheeks: follow lip spreading (smile synergy) plus their own slow drift.
    for nm, sp in (("cheek_left", "spread_left"), ("cheek_right", "spread_right")):
        drift = critically_damped(rng.normal(0, 1, size=(n_frames, 1)), np.array([0.8]), rate_hz)[
            :, 0
        ]
        act[:, col[nm]] = 0.35 * act[:, col[sp]] + 3.5 * drift * env
    # Blinks: independent Poisson processes per eye, only after the rest.
    blinks: list[dict[str, object]] = []
    for nm, eye in (("blink_left", "left"), ("blink_right", "right")):
        rate = rng.uniform(*blink_rate_per_min) / 60.0
        tt = rest_s + rng.exponential(1.0 / rate)
        while tt < rest_s + speech_s - 0.15:
            act[:, col[nm]] += _blink_shape(t_s - tt) * rng.uniform(0.85, 1.0)
            blinks.append({"eye": eye, "onset_s": round(float(tt), 4)})
            tt += 0.3 + rng.exponential(1.0 / rate)
    np.clip(act[:, col["blink_left"]], 0, 1, out=act[:, col["blink_left"]])
    np.clip(act[:, col["blink_right"]], 0, 1, out=act[:, col["blink_right"]])

    disp = talker.displacements_mm(act)
    pos = talker.rest_positions_mm[None] + disp
    info: dict[str, object] = {
        "rest_s": round(rest_s, 4),
        "speech_s": round(speech_s, 4),
        "n_frames": n_frames,
        "blinks": blinks,
        "brow_accents_s": brow_events,
        **syl_info,
    }
    if conditions is not None:
        lab, truth, rec_info = record_sentence(rng, pos, t_s, rest_n, talker, conditions)
        info.update(rec_info)
        return Sentence(f"s{index:02d}", lab, act, rest_s, speech_s, info, truth)
    pos += rng.normal(0.0, NOISE_MM, size=pos.shape)
    if head_motion:
        pos, info["head_motion"] = _apply_head_motion(rng, pos, t_s)
    if occlusions:
        info["occlusions"] = _apply_occlusions(rng, pos, talker, rate_hz)
    return Sentence(f"s{index:02d}", pos, act, rest_s, speech_s, info)


def _rotation_xyz(
    rx: NDArray[np.float64], ry: NDArray[np.float64], rz: NDArray[np.float64]
) -> NDArray[np.float64]:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    one, zero = np.ones_like(rx), np.zeros_like(rx)
    r_x = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(-1, 3, 3)
    r_y = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(-1, 3, 3)
    r_z = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    out: NDArray[np.float64] = r_z @ r_y @ r_x
    return out


def _apply_head_motion(
    rng: np.random.Generator, pos: NDArray[np.float64], t_s: NDArray[np.float64]
) -> tuple[NDArray[np.float64], dict[str, object]]:
    """Rigid head motion about a neck pivot, then placement in the lab."""
    angles = []
    for amp_deg in (3.0, 4.0, 2.0):  # pitch, yaw, roll
        f = rng.uniform(0.15, 0.5, size=2)
        ph = rng.uniform(0, 2 * np.pi, size=2)
        a = amp_deg * (
            0.6 * np.sin(2 * np.pi * f[0] * t_s + ph[0])
            + 0.4 * np.sin(2 * np.pi * f[1] * t_s + ph[1])
        )
        angles.append(np.deg2rad(a))
    r = _rotation_xyz(*angles)
    pivot = np.array([0.0, -120.0, 0.0])
    lab_offset = np.array([150.0, 1550.0, 600.0]) + rng.normal(0, 20.0, size=3)
    shift = rng.normal(0, 3.0, size=3) * np.sin(2 * np.pi * rng.uniform(0.1, 0.3) * t_s)[:, None]
    moved = np.einsum("tij,tnj->tni", r, pos - pivot) + pivot + lab_offset + shift[:, None, :]
    return moved, {
        "pivot_mm": pivot.tolist(),
        "lab_offset_mm": np.round(lab_offset, 3).tolist(),
        "max_angle_deg": round(float(np.rad2deg(np.max(np.abs(angles)))), 3),
    }


def _apply_occlusions(
    rng: np.random.Generator, pos: NDArray[np.float64], talker: Talker, rate_hz: float
) -> list[dict[str, object]]:
    """Blank a few runs of frames per file: mostly short (≤ 90 ms), sometimes long."""
    gaps: list[dict[str, object]] = []
    n_frames, n = pos.shape[:2]
    candidates = np.flatnonzero(~talker.head_fixed)
    for _ in range(int(rng.integers(0, 4))):
        m = int(rng.choice(candidates))
        long_gap = rng.random() < 0.25
        length = int(
            round(rate_hz * (rng.uniform(0.2, 0.5) if long_gap else rng.uniform(0.02, 0.09)))
        )
        start = int(
            rng.integers(int(0.5 * rate_hz), max(int(0.5 * rate_hz) + 1, n_frames - length - 1))
        )
        pos[start : start + length, m] = np.nan
        gaps.append({"marker": talker.layout.names[m], "start_frame": start, "n_frames": length})
    return gaps

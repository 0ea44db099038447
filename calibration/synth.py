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
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import atomic_write_bytes, write_c3d
from facestream.calibration.layout import Layout, default_layout
from numpy.typing import NDArray
from scipy.signal import lfilter

__all__ = [
    "GENERATOR_VERSION",
    "RATE_HZ",
    "HEAD_FIXED_NAMES",
    "Source",
    "Talker",
    "Sentence",
    "Session",
    "make_talker",
    "generate_session",
    "write_session",
    "write_sessions",
]

GENERATOR_VERSION = "1.1.0"
RATE_HZ = 120.0
NOISE_MM = 0.18
# Soft-tissue transmission: low-pass corner of the lagged share, Hz, and the
# lag share at the rim of a field (it grows linearly with distance).
TISSUE_LAG_HZ = 4.0
TISSUE_LAG_RIM = 0.9
HEAD_FIXED_NAMES = ("FH_R", "FH_C", "FH_L", "TMP_R", "TMP_L", "NBR")

# Condyle axis: parallel to x through (y, z) = (-20, 20) mm in head coordinates.
CONDYLE_YZ_MM = (-20.0, 20.0)
# Lip line at the height of the lip corners; markers within this distance of
# it (the corners) are shared by the upper and lower lip.
LIP_LINE_Y_MM = -62.0
LIP_LINE_TOL_MM = 2.0
# Jaw carriage of the skin: the share of the mandible's rotation rises from
# 0 at this height (just above the lip line) to 1 at the lower lip, over
# JAW_CARRY_SPAN_MM; below the lower lip the soft tissue over the chin loses up
# to JAW_CHIN_ATTENUATION of it (reached 36 mm below the lip, at the chin), and
# lateral cheek/masseter tissue up to JAW_LATERAL_ATTENUATION.
JAW_CARRY_TOP_Y_MM = -58.0
JAW_CARRY_SPAN_MM = 10.0
LOWER_LIP_Y_MM = -68.0
JAW_CHIN_ATTENUATION = 0.25
JAW_LATERAL_ATTENUATION = 0.4
# Head-fixed markers are recognised by name in the layout, or, for other
# layouts, as markers above this height (forehead) are treated as rigid.
_FOREHEAD_Y_MM = 45.0


@dataclass(frozen=True, eq=False)
class Source:
    """One facial action and its spatial field.

    Parameters
    ----------
    name : str
    kind : str
        ``"field"`` (displacement = activation × ``field_mm``) or
        ``"rotation"`` (the jaw: activation is an angle in degrees, each
        marker rotates about the condyle axis by ``weights[m]`` × angle).
    side : str
        ``"upper"``, ``"lower"`` or ``"both"``: which side of the lip line
        the field may touch.
    description : str
    weights : ndarray, shape (n_markers,)
        Spatial falloff in [0, 1] after masking.
    field_mm : ndarray, shape (n_markers, 3)
        Displacement per unit activation, mm. For the jaw: the displacement
        of a 1-degree rotation (its linearisation, for reference only).
    lag : ndarray, shape (n_markers,)
        Tissue lag share in [0, 1): a marker far from the source centre
        follows a low-passed activation ``(1 - lag) a + lag · lowpass(a)``,
        because soft tissue transmits the pull with some delay.
    """

    name: str
    kind: str
    side: str
    description: str
    weights: NDArray[np.float64]
    field_mm: NDArray[np.float64]
    lag: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Talker:
    """The anatomy shared by all sessions of one synthetic talker.

    Parameters
    ----------
    layout : Layout
    rest_positions_mm : ndarray, shape (n_markers, 3)
        This talker's rest pose (layout positions plus a fixed anatomical
        perturbation), head coordinates.
    sources : tuple of Source
    upper_mask, lower_mask : ndarray of bool, shape (n_markers,)
        Markers on or above / on or below the lip line.
    head_fixed : ndarray of bool, shape (n_markers,)
    seed : int
    """

    layout: Layout
    rest_positions_mm: NDArray[np.float64]
    sources: tuple[Source, ...]
    upper_mask: NDArray[np.bool_]
    lower_mask: NDArray[np.bool_]
    head_fixed: NDArray[np.bool_]
    seed: int

    @property
    def source_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sources)

    def source(self, name: str) -> Source:
        for s in self.sources:
            if s.name == name:
                return s
        raise KeyError(name)

    def displacements_mm(self, activations: NDArray[np.float64]) -> NDArray[np.float64]:
        """Marker displacements from rest for given source activations.

        Parameters
        ----------
        activations : ndarray, shape (n_frames, n_sources)
            In source order; the jaw column in degrees.

        Returns
        -------
        ndarray, shape (n_frames, n_markers, 3), mm
        """
        act = np.asarray(activations, dtype=np.float64)
        n = self.layout.n_markers
        disp = np.zeros((act.shape[0], n, 3))
        lin = [i for i, s in enumerate(self.sources) if s.kind == "field"]
        if lin:
            a = act[:, lin]
            a_lp = _critically_damped(a, np.full(len(lin), TISSUE_LAG_HZ), RATE_HZ)
            fields = np.stack([self.sources[i].field_mm for i in lin])  # (S, n, 3)
            lag = np.stack([self.sources[i].lag for i in lin])  # (S, n)
            disp += np.einsum("ts,snk->tnk", a, fields * (1.0 - lag)[..., None])
            disp += np.einsum("ts,snk->tnk", a_lp, fields * lag[..., None])
        for i, s in enumerate(self.sources):
            if s.kind != "rotation":
                continue
            # Each marker turns by its own fraction of the jaw angle about the
            # condyle axis: a true rotation, so the motion is not linear.
            phi = np.deg2rad(act[:, i])[:, None] * s.weights[None, :]  # (T, n)
            y0, z0 = CONDYLE_YZ_MM
            dy = self.rest_positions_mm[:, 1] - y0
            dz = self.rest_positions_mm[:, 2] - z0
            c, sn = np.cos(phi), np.sin(phi)
            disp[:, :, 1] += dy * c - dz * sn - dy
            disp[:, :, 2] += dy * sn + dz * c - dz
        return disp


def _wendland(r_mm: NDArray[np.float64], radius_mm: float) -> NDArray[np.float64]:
    q = np.clip(r_mm / radius_mm, 0.0, 1.0)
    out: NDArray[np.float64] = (1.0 - q) ** 4 * (4.0 * q + 1.0)
    return out


def _unit_rows(v: NDArray[np.float64]) -> NDArray[np.float64]:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    out: NDArray[np.float64] = v / np.where(norm > 0, norm, 1.0)
    return out


# name, side, description, centre (x, y, z) mm, radius mm, gain mm, direction rule
_FIELD_SPECS: tuple[tuple[str, str, str, tuple[float, float, float], float, float, str], ...] = (
    (
        "lip_protrusion",
        "both",
        "orbicularis oris: rounding and protrusion of both lips",
        (0.0, -62.0, 101.0),
        68.0,
        7.0,
        "protrude",
    ),
    (
        "spread_left",
        "both",
        "risorius/zygomaticus: left lip corner pulled out and back",
        (25.0, -62.0, 95.0),
        52.0,
        7.0,
        "spread+",
    ),
    (
        "spread_right",
        "both",
        "risorius/zygomaticus: right lip corner pulled out and back",
        (-25.0, -62.0, 95.0),
        52.0,
        7.0,
        "spread-",
    ),
    (
        "upper_lip_raise",
        "upper",
        "levator labii superioris: upper lip raised",
        (0.0, -54.0, 103.0),
        48.0,
        5.0,
        "up",
    ),
    (
        "lower_lip_depress",
        "lower",
        "depressor labii inferioris: lower lip lowered and everted",
        (0.0, -70.0, 101.0),
        48.0,
        4.5,
        "down",
    ),
    (
        "mentalis",
        "lower",
        "mentalis: chin boss raised, lower lip pushed up",
        (0.0, -92.0, 92.0),
        48.0,
        5.0,
        "chin",
    ),
    (
        "blink_left",
        "upper",
        "orbicularis oculi (palpebral): left upper lid closes",
        (32.0, 8.0, 90.0),
        22.0,
        9.0,
        "lid",
    ),
    (
        "blink_right",
        "upper",
        "orbicularis oculi (palpebral): right upper lid closes",
        (-32.0, 8.0, 90.0),
        22.0,
        9.0,
        "lid",
    ),
    (
        "brow_left",
        "upper",
        "frontalis (lateral part): left brow raised",
        (31.0, 24.0, 86.0),
        60.0,
        6.0,
        "brow",
    ),
    (
        "brow_right",
        "upper",
        "frontalis (lateral part): right brow raised",
        (-31.0, 24.0, 86.0),
        60.0,
        6.0,
        "brow",
    ),
    (
        "cheek_left",
        "upper",
        "zygomaticus major / orbicularis oculi: left cheek raised",
        (42.0, -38.0, 86.0),
        56.0,
        6.0,
        "cheek+",
    ),
    (
        "cheek_right",
        "upper",
        "zygomaticus major / orbicularis oculi: right cheek raised",
        (-42.0, -38.0, 86.0),
        56.0,
        6.0,
        "cheek-",
    ),
    (
        "cheek_puff",
        "both",
        "intraoral pressure (stops) and buccinator: both cheeks bulge out",
        (50.0, -58.0, 82.0),
        80.0,
        5.0,
        "puff",
    ),
)
# Sources whose field is mirrored to the other side of the face (x -> -x).
_BILATERAL = frozenset({"cheek_puff"})
SOURCE_NAMES = ("jaw",) + tuple(s[0] for s in _FIELD_SPECS)


# Bony origins (head coordinates, mm) toward which a contracting muscle
# draws the skin of its field.
_ORIGINS_MM: dict[str, tuple[float, float, float]] = {
    "spread+": (70.0, -45.0, 55.0),  # left risorius / zygomaticus: toward the masseter fascia
    "spread-": (-70.0, -45.0, 55.0),
    "up": (0.0, -5.0, 95.0),  # levator labii: infraorbital margin (midline lumped)
    "down": (0.0, -110.0, 85.0),  # depressor labii: mandible below the lip
    "chin": (0.0, -70.0, 80.0),  # mentalis: incisive fossa, up and in
    "cheek+": (70.0, -5.0, 55.0),  # zygomaticus major: zygomatic bone
    "cheek-": (-70.0, -5.0, 55.0),
}


def _directions(
    rule: str, rest: NDArray[np.float64], centre: NDArray[np.float64]
) -> NDArray[np.float64]:
    n = len(rest)
    x = rest[:, 0]
    if rule == "protrude":
        # Forward, and toward the mouth centre laterally (rounding narrows).
        d = np.stack(
            [-0.6 * np.clip((x - centre[0]) / 25.0, -1, 1), np.zeros(n), np.ones(n)], axis=1
        )
    elif rule in _ORIGINS_MM:
        # A muscle pulls the skin toward its bony origin, so the directions
        # fan out over the field instead of being parallel.
        d = np.asarray(_ORIGINS_MM[rule]) - rest
    elif rule == "puff":
        d = np.stack([np.sign(x) * 0.8, np.zeros(n), np.full(n, 0.5)], axis=1)
    elif rule == "lid":
        d = np.tile([0.0, -1.0, 0.15], (n, 1))
    elif rule == "brow":
        d = np.tile([0.0, 1.0, 0.15], (n, 1))
    else:  # pragma: no cover - the table above is closed
        raise ValueError(rule)
    return _unit_rows(d.astype(np.float64))


def make_talker(layout: Layout | None = None, *, seed: int = 0) -> Talker:
    """Build the anatomy of a synthetic talker.

    Parameters
    ----------
    layout : Layout, optional
        Marker layout in head coordinates; default ``face57``. Fields are
        placed by geometry, so any facial layout in the same head frame works.
    seed : int
        Master seed. The anatomy (rest perturbation of 0.7 mm RMS, field
        centres jittered by 1.5 mm, gains by ±10 %) depends only on it.

    Returns
    -------
    Talker

    Examples
    --------
    >>> t = make_talker(seed=0)
    >>> len(t.sources), t.layout.n_markers
    (13, 57)
    """
    layout = layout or default_layout()
    rng = np.random.default_rng([seed, 0])
    n = layout.n_markers
    base = layout.rest_positions_mm
    head_fixed = np.array([nm in HEAD_FIXED_NAMES for nm in layout.names])
    if not head_fixed.any():
        head_fixed = base[:, 1] > _FOREHEAD_Y_MM
    rest = base + rng.normal(0.0, 0.7 / math.sqrt(3.0), size=(n, 3))
    y = base[:, 1]
    upper = y >= LIP_LINE_Y_MM - LIP_LINE_TOL_MM
    lower = y <= LIP_LINE_Y_MM + LIP_LINE_TOL_MM
    movable = ~head_fixed

    sources: list[Source] = []
    # Jaw: how much of the mandible's rotation each skin marker follows.
    # The lower lip sits on the lower incisors and rides the jaw almost
    # fully; the share rises over the 10 mm from just above the lip line to
    # the lower lip, so the shared corners follow about a third of it. Below
    # the lip the skin over the mentum and the jaw line slides over the bone
    # (soft tissue attenuates), and laterally the cheek and masseter tissue is
    # only partly carried, so chin and jaw-line markers move less than the
    # lower lip, as in real speech.
    q = np.clip((JAW_CARRY_TOP_Y_MM - y) / JAW_CARRY_SPAN_MM, 0.0, 1.0)
    carry = q * q * (3.0 - 2.0 * q)
    below_lip = np.clip((LOWER_LIP_Y_MM - y) / 36.0, 0.0, 1.0)
    lateral = np.clip((np.abs(base[:, 0]) - 20.0) / 35.0, 0.0, 1.0)
    lateral = lateral * lateral * (3.0 - 2.0 * lateral)
    transmit = (1.0 - JAW_CHIN_ATTENUATION * below_lip) * (1.0 - JAW_LATERAL_ATTENUATION * lateral)
    jaw_w = carry * transmit * lower * movable
    jaw_w = jaw_w * rng.uniform(0.95, 1.05)
    dy = rest[:, 1] - CONDYLE_YZ_MM[0]
    dz = rest[:, 2] - CONDYLE_YZ_MM[1]
    one_deg = np.deg2rad(1.0) * jaw_w
    jaw_field = np.stack([np.zeros(n), -dz * one_deg, dy * one_deg], axis=1)
    sources.append(
        Source(
            "jaw",
            "rotation",
            "lower",
            "mandible: opening rotation about the condyle axis",
            jaw_w.astype(np.float64),
            jaw_field,
            np.zeros(n),
        )
    )
    for name, side, desc, centre, radius, gain, rule in _FIELD_SPECS:
        c = np.asarray(centre) + rng.normal(0.0, 1.5, size=3)
        dist = np.linalg.norm(base - c, axis=1)
        if name in _BILATERAL:
            dist = np.minimum(dist, np.linalg.norm(base - c * [-1.0, 1.0, 1.0], axis=1))
        w = _wendland(dist, radius)
        mask = movable & (upper if side == "upper" else lower if side == "lower" else True)
        w = w * mask
        g = gain * rng.uniform(0.9, 1.1)
        f = _directions(rule, base, c) * (g * w)[:, None]
        lag = TISSUE_LAG_RIM * np.sqrt(np.clip(dist / radius, 0.0, 1.0)) * (w > 0)
        sources.append(
            Source(name, "field", side, desc, w.astype(np.float64), f.astype(np.float64), lag)
        )
    for s in sources:
        s.weights.setflags(write=False)
        s.field_mm.setflags(write=False)
        s.lag.setflags(write=False)
    return Talker(layout, rest, tuple(sources), upper, lower, head_fixed, seed)


# ----------------------------------------------------------------- time courses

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


def _critically_damped(
    x: NDArray[np.float64], freq_hz: NDArray[np.float64], rate_hz: float
) -> NDArray[np.float64]:
    """Filter step targets (T, S) through 2nd-order critically damped systems."""
    out = np.empty_like(x)
    for j in range(x.shape[1]):
        a = math.exp(-2.0 * math.pi * float(freq_hz[j]) / rate_hz)
        # Start from the first target, so a rest segment stays exactly still.
        zi = np.array([a * x[0, j]])
        y1, _ = lfilter([1.0 - a], [1.0, -a], x[:, j], zi=zi)
        y2, _ = lfilter([1.0 - a], [1.0, -a], y1, zi=zi)
        out[:, j] = y2
    return out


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
    """

    name: str
    positions_mm: NDArray[np.float64]
    activations: NDArray[np.float64]
    rest_s: float
    speech_s: float
    info: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Session:
    """A generated session: the talker, its sentences and the session seed."""

    name: str
    talker: Talker
    sentences: tuple[Sentence, ...]
    session_seed: tuple[int, int]
    options: dict[str, object]


def _session_rng(seed: int, session: str) -> tuple[np.random.Generator, tuple[int, int]]:
    words = (int(seed), zlib.crc32(session.encode("utf-8")))
    return np.random.default_rng(list(words)), words


def _speech_targets(
    rng: np.random.Generator, n_frames: int, rest_n: int, rate_hz: float
) -> tuple[NDArray[np.float64], dict[str, object]]:
    """Step targets (n_frames, 7) for jaw, protrusion, spread L/R, ULR, LLD, mentalis."""
    targets = np.zeros((n_frames, 8))
    syl_rate = rng.uniform(4.0, 6.0)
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


def _generate_sentence(
    talker: Talker,
    rng: np.random.Generator,
    index: int,
    *,
    rate_hz: float,
    blink_rate_per_min: tuple[float, float],
    occlusions: bool,
    head_motion: bool,
) -> Sentence:
    rest_s = float(rng.uniform(0.3, 0.5))
    speech_s = float(rng.uniform(1.5, 3.5))
    rest_n = int(round(rest_s * rate_hz))
    n_frames = rest_n + int(round(speech_s * rate_hz))
    names = SOURCE_NAMES
    col = {nm: i for i, nm in enumerate(names)}
    act = np.zeros((n_frames, len(names)))

    targets, syl_info = _speech_targets(rng, n_frames, rest_n, rate_hz)
    # Articulator bandwidths (Hz): the jaw is the heaviest, the lips faster.
    freqs = np.array([5.5, 7.0, 7.0, 7.0, 7.5, 7.5, 6.0, 6.0]) * rng.uniform(0.9, 1.1, size=8)
    smooth = _critically_damped(targets, freqs, rate_hz)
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
    env = _critically_damped(speaking[:, None], np.array([1.5]), rate_hz)[:, 0]
    for nm in ("brow_left", "brow_right"):
        drift = _critically_damped(rng.normal(0, 1, size=(n_frames, 1)), np.array([0.6]), rate_hz)[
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
        drift = _critically_damped(rng.normal(0, 1, size=(n_frames, 1)), np.array([0.8]), rate_hz)[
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
    pos += rng.normal(0.0, NOISE_MM, size=pos.shape)
    info: dict[str, object] = {
        "rest_s": round(rest_s, 4),
        "speech_s": round(speech_s, 4),
        "n_frames": n_frames,
        "blinks": blinks,
        "brow_accents_s": brow_events,
        **syl_info,
    }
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


def generate_session(
    talker: Talker,
    session: str = "a",
    *,
    n_sentences: int = 50,
    rate_hz: float = RATE_HZ,
    occlusions: bool = False,
    head_motion: bool = False,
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

    Returns
    -------
    Session
    """
    if n_sentences < 1:
        raise ValueError("n_sentences must be at least 1")
    rng, words = _session_rng(talker.seed, session)
    # Blink rate is a trait of the session (alertness), within 10-20 per minute.
    lo = rng.uniform(10.0, 16.0)
    blink_range = (lo, lo + 4.0)
    sentences = tuple(
        _generate_sentence(
            talker,
            rng,
            i + 1,
            rate_hz=rate_hz,
            blink_rate_per_min=blink_range,
            occlusions=occlusions,
            head_motion=head_motion,
        )
        for i in range(n_sentences)
    )
    return Session(
        session,
        talker,
        sentences,
        words,
        {"occlusions": occlusions, "head_motion": head_motion, "rate_hz": rate_hz},
    )


def _r4(values: object) -> object:
    """Arrays as nested lists rounded to 0.1 µm, for JSON."""
    out: object = np.round(np.asarray(values, dtype=float), 4).tolist()
    return out


def _manifest(session: Session, master_seed: int) -> dict[str, object]:
    t = session.talker
    lay = t.layout
    return {
        "generator": "facestream.calibration.synth",
        "generator_version": GENERATOR_VERSION,
        "seed": master_seed,
        "session": session.name,
        "session_seed": list(session.session_seed),
        "rate_hz": session.options["rate_hz"],
        "units": "mm",
        "coordinates": "lab" if session.options["head_motion"] else "head",
        "noise_mm": NOISE_MM,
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
        "rest_positions_mm": _r4(t.rest_positions_mm),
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
        "sentence_durations_s": [round(s.rest_s + s.speech_s, 4) for s in session.sentences],
        "sentences": [{"file": f"{s.name}.c3d", **s.info} for s in session.sentences],
    }


def write_session(session: Session, folder: str | Path, *, master_seed: int) -> list[Path]:
    """Write ``sNN.c3d`` files and ``manifest.json`` into ``folder`` (atomically each).

    Returns
    -------
    list of Path
        The files written, sentence files first.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rate = float(session.options["rate_hz"])  # type: ignore[arg-type]
    written = []
    for s in session.sentences:
        p = out / f"{s.name}.c3d"
        write_c3d(p, session.talker.layout.names, s.positions_mm, rate, units="mm")
        written.append(p)
    man = out / "manifest.json"
    atomic_write_bytes(man, (json.dumps(_manifest(session, master_seed), indent=1) + "\n").encode())
    written.append(man)
    return written


def write_sessions(
    out: str | Path,
    *,
    seed: int = 0,
    sessions: Sequence[str] = ("a", "b"),
    n_sentences: int = 50,
    occlusions: bool = False,
    head_motion: bool = False,
    layout: Layout | None = None,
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
    layout : Layout, optional

    Returns
    -------
    dict
        Session name -> files written.
    """
    talker = make_talker(layout, seed=seed)
    result: dict[str, list[Path]] = {}
    for name in sessions:
        ses = generate_session(
            talker, name, n_sentences=n_sentences, occlusions=occlusions, head_motion=head_motion
        )
        result[name] = write_session(ses, Path(out) / name, master_seed=seed)
    return result

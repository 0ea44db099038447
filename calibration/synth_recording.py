"""The synthetic talker re-recorded the way a lab records: generator 2.0's recording conditions.

Generator 1 wrote every session with the talker's exact marker placement,
white noise of 0.18 mm and (optionally) a gentle head motion, so all
sessions of a seed shared anatomy and placement and every selector looked
perfectly stable. A *recording* here is one session as a motion-capture lab
would take it (issue 10):

* **placement** - the first session carries the talker's own placement; every
  later one is a real second recording: each marker re-attached 1-3 mm away
  (random direction), the whole face scaled by 1 ± 5 % (another capture
  calibration, or another day's head size estimate), and the speaking rate
  multiplied by 0.7-1.3;
* **noise** - white, per coordinate, of a level drawn per session in
  0.1-0.3 mm (:data:`NOISE_RANGE_MM`);
* **head motion** - the head moves rigidly about a neck pivot by a slow
  rotation of 2-4 degrees and a translation of 2-5 mm (components of
  0.1-0.8 Hz, :data:`HEAD_MOTION_BAND_HZ`), and the whole session sits in a
  *lab frame*: z up, an arbitrary heading, 1.5 m from the lab origin. The six
  head-fixed markers (forehead, temples, nose bridge) ride the skull exactly;
* **occlusions** - one to four gaps of 5-40 frames per sentence on facial
  markers during speech, a few 1-3 frame dropouts, and now and then a short
  gap on a head marker.

The ground truth stays in head coordinates: :class:`SentenceTruth` holds each
frame's true pose (head -> lab) and, for every blanked sample, the marker's
true head-coordinate position with and without noise. With the file's own
lab samples that gives the complete true head-coordinate recording
(:meth:`SentenceTruth.head_positions_mm`), which tests and
``benchmarks/recordings_report.py`` measure the preprocessing against.
:func:`write_truth` / :func:`read_truth` keep it in ``truth.npz`` beside the
manifest (compact: the pose and the blanked samples only).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facestream.calibration.atomic_file import atomic_path
from facestream.calibration.synth_anatomy import Talker, make_talker
from numpy.typing import NDArray

__all__ = [
    "HEAD_MOTION_BAND_HZ",
    "NOISE_RANGE_MM",
    "RecordingConditions",
    "SentenceTruth",
    "draw_conditions",
    "read_truth",
    "record_sentence",
    "recorded_talker",
    "write_truth",
]

NOISE_RANGE_MM = (0.1, 0.3)
REATTACH_RANGE_MM = (1.0, 3.0)
SCALE_RANGE = (0.95, 1.05)
RATE_FACTOR_RANGE = (0.7, 1.3)
HEAD_ANGLE_RANGE_DEG = (2.0, 4.0)
HEAD_SHIFT_RANGE_MM = (2.0, 5.0)
#: Frequencies of the head's rigid motion, Hz: slow posture changes and nods.
HEAD_MOTION_BAND_HZ = (0.1, 0.8)
GAP_FRAMES_RANGE = (5, 40)
_NECK_PIVOT_MM = np.array([0.0, -120.0, -20.0])
# Head frame (y up, z forward) -> lab frame (z up, y forward): +90 degrees about x.
_HEAD_TO_LAB_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class RecordingConditions:
    """How one session is recorded (drawn once per session by :func:`draw_conditions`).

    Parameters
    ----------
    noise_mm : float
        White marker noise, SD per coordinate, mm.
    rate_factor : float
        Speaking-rate factor applied to the syllable rate.
    scale : float
        Face scale about the head origin.
    reattach_mm : ndarray, shape (n_markers, 3)
        Marker re-attachment offsets, head coordinates, mm (zero for the
        first session).
    lab_rotation : ndarray, shape (3, 3)
        Head frame -> lab frame orientation of the session.
    lab_offset_mm : ndarray, shape (3,)
        Lab position of the neck pivot, mm.
    max_angle_deg, max_shift_mm : float
        Amplitude of the head's rotation and translation during a sentence.
    occlusions : bool
        Blank gaps (NaN runs).
    """

    noise_mm: float
    rate_factor: float
    scale: float
    reattach_mm: NDArray[np.float64]
    lab_rotation: NDArray[np.float64]
    lab_offset_mm: NDArray[np.float64]
    max_angle_deg: float
    max_shift_mm: float
    occlusions: bool = True

    def describe(self) -> dict[str, object]:
        """The conditions for the manifest (JSON-ready)."""
        norms = np.linalg.norm(self.reattach_mm, axis=1)
        return {
            "noise_mm": round(self.noise_mm, 4),
            "speaking_rate_factor": round(self.rate_factor, 4),
            "scale": round(self.scale, 5),
            "reattached_markers": int(np.count_nonzero(norms > 0)),
            "reattach_mm_range": [round(float(norms.min()), 3), round(float(norms.max()), 3)],
            "lab_rotation": np.round(self.lab_rotation, 6).tolist(),
            "lab_offset_mm": np.round(self.lab_offset_mm, 3).tolist(),
            "head_max_angle_deg": round(self.max_angle_deg, 3),
            "head_max_shift_mm": round(self.max_shift_mm, 3),
            "head_motion_band_hz": list(HEAD_MOTION_BAND_HZ),
            "occlusions": self.occlusions,
            "gap_frames_range": list(GAP_FRAMES_RANGE),
        }


def _rotation_about(
    axis: NDArray[np.float64], angle_rad: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rotations (T, 3, 3) about unit axes (T, 3) by angles (T,) (Rodrigues)."""
    k = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    kx = np.zeros(k.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx[..., 1, 0], kx[..., 2, 0], kx[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(angle_rad)[..., None, None], np.cos(angle_rad)[..., None, None]
    out: NDArray[np.float64] = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    return out


def draw_conditions(
    rng: np.random.Generator, n_markers: int, *, reattach: bool, occlusions: bool = True
) -> RecordingConditions:
    """Draw a session's recording conditions.

    Parameters
    ----------
    rng : numpy.random.Generator
        The session's own generator for conditions.
    n_markers : int
    reattach : bool
        A second recording: markers re-attached, face scaled, rate changed.
    occlusions : bool

    Returns
    -------
    RecordingConditions
    """
    noise = float(rng.uniform(*NOISE_RANGE_MM))
    heading = float(rng.uniform(0.0, 2.0 * math.pi))
    lab_rot = _rotation_about(np.array([0.0, 0.0, 1.0]), np.array(heading)) @ _HEAD_TO_LAB_UP
    lab_offset = np.array([0.0, 0.0, 1500.0]) + rng.uniform(-400.0, 400.0, size=3) * [1, 1, 0.2]
    angle = float(rng.uniform(*HEAD_ANGLE_RANGE_DEG))
    shift = float(rng.uniform(*HEAD_SHIFT_RANGE_MM))
    offsets = np.zeros((n_markers, 3))
    scale, rate = 1.0, 1.0
    if reattach:
        d = rng.normal(size=(n_markers, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        offsets = d * rng.uniform(*REATTACH_RANGE_MM, size=(n_markers, 1))
        scale = float(rng.uniform(*SCALE_RANGE))
        rate = float(rng.uniform(*RATE_FACTOR_RANGE))
    return RecordingConditions(
        noise, rate, scale, offsets, lab_rot, lab_offset, angle, shift, occlusions
    )


def recorded_talker(talker: Talker, cond: RecordingConditions) -> Talker:
    """The talker with this session's marker placement (re-attached markers).

    The anatomy (source centres and gains, the rest perturbation) comes from
    the same seed; only the points of the skin the markers sit on move, so
    each field is evaluated where the re-attached marker now is. The face
    scale is applied to the recorded positions (:func:`record_sentence`).
    """
    if not np.any(cond.reattach_mm):
        return talker
    lay = talker.layout
    moved = dataclasses.replace(lay, rest_positions_mm=lay.rest_positions_mm + cond.reattach_mm)
    return make_talker(moved, seed=talker.seed)


@dataclass(frozen=True, eq=False)
class SentenceTruth:
    """The ground truth of one recorded sentence, in head coordinates.

    Parameters
    ----------
    rotation : ndarray, shape (n_frames, 3, 3)
        True head -> lab rotation per frame.
    translation_mm : ndarray, shape (n_frames, 3)
        ``lab = rotation @ head + translation_mm``.
    gap_frames, gap_markers : ndarray of int, shape (n_gap_samples,)
        The blanked samples.
    gap_clean_mm : ndarray, shape (n_gap_samples, 3)
        True noise-free head-coordinate positions of the blanked samples.
    gap_noisy_mm : ndarray, shape (n_gap_samples, 3)
        The same with the marker noise the sample would have had.
    """

    rotation: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    gap_frames: NDArray[np.int64]
    gap_markers: NDArray[np.int64]
    gap_clean_mm: NDArray[np.float64]
    gap_noisy_mm: NDArray[np.float64]

    def gap_mask(self, n_markers: int) -> NDArray[np.bool_]:
        """Blanked samples, shape (n_frames, n_markers)."""
        mask = np.zeros((self.rotation.shape[0], n_markers), dtype=bool)
        mask[self.gap_frames, self.gap_markers] = True
        return mask

    def head_positions_mm(self, lab_positions_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """The true head-coordinate recording: noisy samples, no gaps.

        Parameters
        ----------
        lab_positions_mm : ndarray, shape (n_frames, n_markers, 3)
            The sentence file as recorded (lab coordinates, NaN gaps).

        Returns
        -------
        ndarray, shape (n_frames, n_markers, 3)
            What a perfect head alignment and a perfect gap fill would give.
        """
        lab = np.asarray(lab_positions_mm, dtype=np.float64)
        head = np.einsum("fji,fmj->fmi", self.rotation, lab - self.translation_mm[:, None, :])
        head[self.gap_frames, self.gap_markers] = self.gap_noisy_mm
        out: NDArray[np.float64] = head
        return out


def _smooth_wave(rng: np.random.Generator, t_s: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """n independent sums of three sinusoids in the head-motion band, each peaking at 1."""
    lo, hi = HEAD_MOTION_BAND_HZ
    f = rng.uniform(lo, hi, size=(n, 3))
    ph = rng.uniform(0.0, 2.0 * math.pi, size=(n, 3))
    c = rng.uniform(0.3, 1.0, size=(n, 3))
    w = np.einsum("kc,kct->kt", c, np.sin(2 * math.pi * f[:, :, None] * t_s + ph[:, :, None]))
    out: NDArray[np.float64] = w / np.max(np.abs(w), axis=1, keepdims=True)
    return out


def _head_pose(
    rng: np.random.Generator, t_s: NDArray[np.float64], cond: RecordingConditions
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """True head -> lab pose per frame: rotation (T, 3, 3), translation (T, 3)."""
    n = t_s.shape[0]
    # Pitch dominates (nods), yaw and roll smaller; a per-sentence posture offset.
    share = np.array([1.0, rng.uniform(0.4, 0.9), rng.uniform(0.2, 0.5)])
    waves = _smooth_wave(rng, t_s, 6)
    angles = np.deg2rad(cond.max_angle_deg) * share[:, None] * waves[:3]  # (3, T)
    rot = np.broadcast_to(np.eye(3), (n, 3, 3))
    for axis, a in zip(np.eye(3), angles, strict=True):
        rot = _rotation_about(np.broadcast_to(axis, (n, 3)), a) @ rot
    direction = rng.normal(size=3)
    direction = np.abs(direction) / np.linalg.norm(direction)
    shift = cond.max_shift_mm * direction[:, None] * waves[3:]  # (3, T)
    r_lab = cond.lab_rotation @ rot
    # lab = L (R (x - p) + p + s) + o  =>  rotation L R, translation L (p - R p + s) + o.
    local = _NECK_PIVOT_MM[None, :] - np.einsum("tij,j->ti", rot, _NECK_PIVOT_MM) + shift.T
    translation = local @ cond.lab_rotation.T + cond.lab_offset_mm
    return r_lab, translation


def _gaps(
    rng: np.random.Generator,
    n_frames: int,
    rest_n: int,
    movable: NDArray[np.int64],
    head: NDArray[np.int64],
) -> list[tuple[int, int, int]]:
    """(marker, start, length) of the gaps of one sentence."""
    out: list[tuple[int, int, int]] = []
    lo_len, hi_len = GAP_FRAMES_RANGE
    end = n_frames - 2
    for _ in range(int(rng.integers(1, 5))):
        length = int(rng.integers(lo_len, hi_len + 1))
        if end - length <= rest_n:
            continue
        start = int(rng.integers(rest_n, end - length))
        out.append((int(rng.choice(movable)), start, length))
    for _ in range(int(rng.poisson(1.0))):
        length = int(rng.integers(1, 4))
        out.append((int(rng.choice(movable)), int(rng.integers(1, end - length)), length))
    if rng.random() < 0.2:
        length = int(rng.integers(3, 16))
        out.append((int(rng.choice(head)), int(rng.integers(1, end - length)), length))
    return out


def record_sentence(
    rng: np.random.Generator,
    clean_head_mm: NDArray[np.float64],
    t_s: NDArray[np.float64],
    rest_n: int,
    talker: Talker,
    cond: RecordingConditions,
) -> tuple[NDArray[np.float64], SentenceTruth, dict[str, object]]:
    """Record one sentence: scale, noise, head motion in the lab, occlusions.

    Parameters
    ----------
    rng : numpy.random.Generator
        The session's generator.
    clean_head_mm : ndarray, shape (n_frames, n_markers, 3)
        Noise-free positions in head coordinates (rest + facial motion).
    t_s : ndarray, shape (n_frames,)
    rest_n : int
        Frames of the opening rest (no gap starts there).
    talker : Talker
        The session's (re-attached) talker; its head-fixed markers.
    cond : RecordingConditions

    Returns
    -------
    lab_mm : ndarray, shape (n_frames, n_markers, 3)
        What the file holds: lab coordinates, NaN gaps.
    truth : SentenceTruth
    info : dict
        For the manifest (pose amplitude, gaps).
    """
    clean = clean_head_mm * cond.scale
    noisy = clean + rng.normal(0.0, cond.noise_mm, size=clean.shape)
    rot, trans = _head_pose(rng, t_s, cond)
    lab = np.einsum("tij,tmj->tmi", rot, noisy) + trans[:, None, :]
    movable = np.flatnonzero(~talker.head_fixed)
    head = np.flatnonzero(talker.head_fixed)
    gaps = _gaps(rng, clean.shape[0], rest_n, movable, head) if cond.occlusions else []
    mask = np.zeros(clean.shape[:2], dtype=bool)
    for m, a, length in gaps:
        mask[a : a + length, m] = True
    frames, markers = np.nonzero(mask)
    truth = SentenceTruth(
        rot,
        trans,
        frames.astype(np.int64),
        markers.astype(np.int64),
        clean[frames, markers],
        noisy[frames, markers],
    )
    lab[mask] = np.nan
    names = talker.layout.names
    info: dict[str, object] = {
        "gaps": [{"marker": names[m], "start_frame": a, "n_frames": n} for m, a, n in gaps],
        "head_motion": {"pivot_mm": _NECK_PIVOT_MM.tolist()},
    }
    return lab, truth, info


_TRUTH_FIELDS = (
    "rotation",
    "translation_mm",
    "gap_frames",
    "gap_markers",
    "gap_clean_mm",
    "gap_noisy_mm",
)


def write_truth(path: str | Path, truths: dict[str, SentenceTruth]) -> None:
    """Write sentence truths (name -> :class:`SentenceTruth`) as one npz, atomically."""
    arrays: dict[str, NDArray[np.generic]] = {}
    for name, tr in truths.items():
        for f in _TRUTH_FIELDS:
            arrays[f"{name}/{f}"] = np.asarray(getattr(tr, f))
    with atomic_path(Path(path), suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]


def read_truth(path: str | Path) -> dict[str, SentenceTruth]:
    """Read ``truth.npz`` (as :func:`write_truth` writes it): sentence name -> truth."""
    out: dict[str, dict[str, NDArray[np.generic]]] = {}
    with np.load(Path(path), allow_pickle=False) as z:
        for key in z.files:
            name, f = key.split("/", 1)
            out.setdefault(name, {})[f] = z[key]
    return {name: SentenceTruth(**fields) for name, fields in out.items()}  # type: ignore[arg-type]

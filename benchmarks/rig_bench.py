"""Per-frame cost of the blendshape solve: the factored NNLS against scipy's nnls on 3n x S.

Run: ``.venv/bin/python benchmarks/rig_bench.py``. Prints microseconds per frame of
``Rig.solve_displacements`` (S = 52, 43 seen shapes) on random faces (30 % of the seen
shapes active, never both of an antagonist pair, 0.2 mm noise): the default rig, whose
solve keeps antagonist pairs apart (a second NNLS in the frames where both come out
active), the same rig without antagonists, with temporal smoothing, and the plain
baseline (scipy's nnls on the tall 171 x 52 matrix, antagonists not kept apart), and
the ratios.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from facestream.calibration.rig import ARKIT_ANTAGONISTS, ARKIT_NAMES, UNSEEN_NAMES
from facestream.calibration.rig_default import default_rig
from scipy.optimize import nnls


def random_faces(rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """Weights (N, 52): 30 % of the seen shapes active, no antagonist pair together."""
    seen = [i for i, n in enumerate(ARKIT_NAMES) if n not in UNSEEN_NAMES]
    w = np.zeros((n_frames, len(ARKIT_NAMES)))
    w[:, seen] = rng.random((n_frames, len(seen))) * (rng.random((n_frames, len(seen))) < 0.3)
    for a, b in ARKIT_ANTAGONISTS:
        ia, ib = ARKIT_NAMES.index(a), ARKIT_NAMES.index(b)
        w[(w[:, ia] > 0) & (w[:, ib] > 0), ib] = 0.0
    return w


def _per_frame_us(solve, disp: np.ndarray) -> float:
    t0 = time.perf_counter()
    for i in range(len(disp)):
        solve(disp[i : i + 1])
    return (time.perf_counter() - t0) / len(disp) * 1e6


def main(n_frames: int = 2000) -> None:
    rig = default_rig()
    plain = dataclasses.replace(rig, antagonists=())
    rng = np.random.default_rng(0)
    disp = rig.displacements(random_faces(rng, n_frames))
    disp += rng.normal(0.0, 0.2, (n_frames, rig.n_markers, 3))
    basis = rig.displacements_mm.reshape(rig.n_shapes, -1).T

    def smoothed(d: np.ndarray) -> None:
        nonlocal last
        last = rig.solve_displacements(d, smoothing_mm2=30.0, previous=last)[0]

    last = None
    for _ in range(2):  # the second round is reported: caches and factors warm
        ours = _per_frame_us(rig.solve_displacements, disp)
        no_pairs = _per_frame_us(plain.solve_displacements, disp)
        last = None
        smooth = _per_frame_us(smoothed, disp)
        base = _per_frame_us(lambda d: np.clip(nnls(basis, d.ravel())[0], 0.0, 1.0), disp)
    print(f"rig solve, one frame per call, antagonists kept apart: {ours:.0f} us/frame")
    print(f"the same rig without antagonists: {no_pairs:.0f} us/frame")
    print(f"rig solve with smoothing (mu = 30 mm^2): {smooth:.0f} us/frame")
    print(f"baseline scipy nnls on the 171 x 52 matrix: {base:.0f} us/frame")
    print(f"ratio baseline/ours: {base / ours:.2f}x (without antagonists {base / no_pairs:.2f}x)")
    speech(rig, basis)


def speech(rig, basis: np.ndarray, n_sentences: int = 3) -> None:
    """The talker's speech, frame by frame with the previous weights: p50 and p99 per frame."""
    from facestream.calibration.synth import generate_session, make_talker

    session = generate_session(make_talker(seed=0), "a", n_sentences=n_sentences)
    positions = np.concatenate([s.positions_mm for s in session.sentences])
    opening = np.concatenate([s.positions_mm[: int(s.rest_s * 120)] for s in session.sentences])
    disp = positions - np.median(opening, axis=0)

    def times_us(solve) -> np.ndarray:
        out = np.empty(len(disp))
        for i in range(len(disp)):
            t0 = time.perf_counter()
            solve(disp[i : i + 1])
            out[i] = time.perf_counter() - t0
        return out * 1e6

    def streamed(d: np.ndarray) -> None:
        nonlocal last
        last = rig.solve_displacements(d, previous=last)[0]

    for _ in range(2):  # the second round is reported
        last = None
        ours = times_us(streamed)
        base = times_us(lambda d: np.clip(nnls(basis, d.ravel())[0], 0.0, 1.0))
    p50, p99 = np.percentile(ours, [50, 99])
    b50, b99 = np.percentile(base, [50, 99])
    print(
        f"talker's speech ({len(disp)} frames), one frame per call after the one before, "
        f"p50 / p99: rig solve (antagonists kept apart) {p50:.0f} / {p99:.0f} us, baseline "
        f"scipy nnls {b50:.0f} / {b99:.0f} us; ratio {b50 / p50:.2f}x / {b99 / p99:.2f}x"
    )


if __name__ == "__main__":
    main()

"""Per-frame cost of the blendshape solve: the factored NNLS against scipy's nnls on 3n x S.

Run: ``.venv/bin/python benchmarks/rig_bench.py``. Prints microseconds per frame of
``Rig.solve_displacements`` (S = 52, 43 seen shapes), with and without temporal smoothing,
and of the plain baseline, and the ratio.
"""

from __future__ import annotations

import time

import numpy as np
from facestream.calibration.rig_default import default_rig
from scipy.optimize import nnls


def main(n_frames: int = 2000) -> None:
    rig = default_rig()
    rng = np.random.default_rng(0)
    w = rng.random((n_frames, rig.n_shapes)) * (rng.random((n_frames, rig.n_shapes)) < 0.3)
    disp = rig.displacements(w) + rng.normal(0.0, 0.2, (n_frames, rig.n_markers, 3))
    basis = rig.displacements_mm.reshape(rig.n_shapes, -1).T
    for _ in range(2):
        t0 = time.perf_counter()
        for i in range(n_frames):
            rig.solve_displacements(disp[i : i + 1])
        ours = (time.perf_counter() - t0) / n_frames * 1e6
        t0 = time.perf_counter()
        last = None
        for i in range(n_frames):
            last = rig.solve_displacements(disp[i : i + 1], smoothing_mm2=30.0, previous=last)[0]
        smooth = (time.perf_counter() - t0) / n_frames * 1e6
        t0 = time.perf_counter()
        for i in range(n_frames):
            np.clip(nnls(basis, disp[i].ravel())[0], 0.0, 1.0)
        base = (time.perf_counter() - t0) / n_frames * 1e6
    print(f"rig solve, one frame per call: {ours:.0f} us/frame")
    print(f"rig solve with smoothing (mu = 30 mm^2): {smooth:.0f} us/frame")
    print(f"baseline scipy nnls on the 171 x 52 matrix: {base:.0f} us/frame")
    print(f"ratio baseline/ours: {base / ours:.2f}x")


if __name__ == "__main__":
    main()

"""Benchmark: the rigid solver (calibration.kabsch.solve_rigid) against the code it replaced.

Head markers (m = 4, the service's reference set) seen in lab coordinates
with 0.1 mm noise, fitted onto their rest positions. Two figures, each beside
its baseline measured in the same run, as a ratio:

1. One frame (N = 1): ``solve_rigid`` against the former scalar QCP solver
   of ``service/pipeline.py`` (``_fast_rigid``: Horn's quaternion method with
   Theobald's Newton iteration, pure Python floats). Target: ratio <= 2.
2. A batch (N = 1000, per frame): ``solve_rigid`` against the former stacked
   SVD of ``FramePipeline._apply_head_batch``. Target: ratio <= 1.

Baseline 1 is read from commit 0ea9d41 through git (benchmarks/git_baseline.py),
baseline 2 is condensed from the same commit (the pipeline was rewritten after
it and calls ``solve_rigid``); they are the baseline only.
Extra lines give ``solve_rigid`` with a mask (one occluded marker, and 5 %
of the frames with one occluded), ``fit_rigid`` (the validating boundary)
and ``quaternions_from_rotations``.

Run: ``.venv/bin/python benchmarks/rigid_bench.py``. Best of several
repeats, interleaved; prints figures only, asserts nothing.
"""

from __future__ import annotations

import sys
import timeit
from collections.abc import Callable
from typing import Any

import numpy as np
from facestream.calibration.kabsch import fit_rigid, quaternions_from_rotations, solve_rigid
from git_baseline import load_functions
from numpy.typing import NDArray

REST_MM = np.array([[-35.0, 55, 76.7], [0, 60, 83.8], [35, 55, 76.7], [0, 2, 102.9]])

# --------------------------------------------------------------------------
# baseline 1: the former single-frame solver, read from service/pipeline.py
# at 0ea9d41 (git history; benchmarks/git_baseline.py), not copied here.

_BASELINE_1 = load_functions("0ea9d41", "service/pipeline.py", ("_det3", "_fast_rigid"))
if _BASELINE_1 is None:
    sys.exit("rigid_bench: commit 0ea9d41 is not in this checkout (the baseline comes from git)")
_fast_rigid = _BASELINE_1["_fast_rigid"]


# --------------------------------------------------------------------------
# baseline 2: the former stacked SVD of FramePipeline._apply_head_batch @ 0ea9d41


def _stacked_svd(
    head: NDArray[np.float64], rest: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    c_src = head.mean(axis=1)  # (G, 3)
    c_tgt = rest.mean(axis=0)  # (3,)
    cov = np.matmul((head - c_src[:, None, :]).transpose(0, 2, 1), rest - c_tgt)  # (G, 3, 3)
    u, sv, vt = np.linalg.svd(cov)
    v = vt.transpose(0, 2, 1)
    ut = u.transpose(0, 2, 1)
    d = np.sign(np.linalg.det(np.matmul(v, ut)))
    d[d == 0] = 1.0
    v[:, :, 2] *= d[:, None]
    rot = np.matmul(v, ut)  # (G, 3, 3), x_head = R x_stream + t
    trans = c_tgt - np.einsum("gij,gj->gi", rot, c_src)
    ok = sv[:, 1] > 1e-9 * np.maximum(sv[:, 0], 1e-300)
    return rot, trans, ok


# --------------------------------------------------------------------------
# the measurement


def observed_heads(n: int, seed: int = 0) -> NDArray[np.float64]:
    """(n, 4, 3) head markers in lab coordinates: random poses, 0.1 mm noise."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        axis=1,
    )
    lab = rng.normal(0.0, 300.0, (n, 1, 3)) + [0.0, 0.0, 1500.0]
    return np.asarray(REST_MM @ rot + lab + rng.normal(0.0, 0.1, (n, 4, 3)))


def best_us(cases: dict[str, Callable[[], Any]], number: int, rounds: int = 7) -> dict[str, float]:
    """Best time per call (µs) of each case, the cases interleaved round by round."""
    best = {name: float("inf") for name in cases}
    for fn in cases.values():
        fn()  # warm-up
    for _ in range(rounds):
        for name, fn in cases.items():
            t = min(timeit.repeat(fn, number=number, repeat=3)) / number
            best[name] = min(best[name], t * 1e6)
    return best


def main() -> int:
    # x_head = R x_lab + t: observed markers (source) onto the rest set (target).
    one = observed_heads(1)
    one_frame = one[0]
    hidden = np.ones((1, 4), dtype=bool)
    hidden[0, 1] = False
    one_hidden = one.copy()
    one_hidden[0, 1] = np.nan
    all_seen = np.ones((1, 4), dtype=bool)

    many = observed_heads(1000, seed=1)
    n = many.shape[0]
    some_hidden = np.ones((n, 4), dtype=bool)
    some_hidden[::20, 2] = False  # 5 % of the frames lose one marker
    many_hidden = np.where(some_hidden[..., None], many, np.nan)

    # The same answer (where both fit), so the figures compare like with like.
    fits = solve_rigid(many, REST_MM)
    rot_old, trans_old, ok_old = _stacked_svd(many, REST_MM)
    scalar = _fast_rigid(one_frame, REST_MM)
    assert scalar is not None
    print(f"agreement: stacked SVD vs solve_rigid, max |dR| = "
          f"{np.abs(fits.rotation - rot_old).max():.1e}, max |dt| = "
          f"{np.abs(fits.translation_mm - trans_old).max():.1e} mm, ok "
          f"{int(fits.ok.sum())}/{n} vs {int(ok_old.sum())}/{n}; scalar QCP vs solve_rigid, "
          f"max |dR| = {np.abs(solve_rigid(one, REST_MM).rotation[0] - scalar[0]).max():.1e}")

    t1 = best_us(
        {
            "old": lambda: _fast_rigid(one_frame, REST_MM),
            "new": lambda: solve_rigid(one, REST_MM),
            "new, mask all True": lambda: solve_rigid(one, REST_MM, all_seen),
            "old, 3 visible": lambda: _fast_rigid(one_frame[hidden[0]], REST_MM[hidden[0]]),
            "new, mask 1 hidden": lambda: solve_rigid(one_hidden, REST_MM, hidden),
            "fit_rigid": lambda: fit_rigid(one_frame, REST_MM),
            "quaternions_from_rotations": lambda: quaternions_from_rotations(fits.rotation[:1]),
        },
        number=2000,
    )
    tn = best_us(
        {
            "old": lambda: _stacked_svd(many, REST_MM),
            "new": lambda: solve_rigid(many, REST_MM),
            "new, mask": lambda: solve_rigid(many_hidden, REST_MM, some_hidden),
            "quaternions_from_rotations": lambda: quaternions_from_rotations(fits.rotation),
        },
        number=20,
    )
    w = 46
    print()
    print(f"{'':<{w}}{'baseline':>12}{'solve_rigid':>13}{'ratio':>8}")
    print(f"{'N = 1, m = 4 (µs per frame)':<{w}}{t1['old']:>12.2f}{t1['new']:>13.2f}"
          f"{t1['new'] / t1['old']:>7.2f}x   (target <= 2x; baseline: scalar QCP)")
    print(f"{'  mask given, all True':<{w}}{t1['old']:>12.2f}{t1['new, mask all True']:>13.2f}"
          f"{t1['new, mask all True'] / t1['old']:>7.2f}x")
    print(f"{'  one marker hidden (baseline on 3 points)':<{w}}{t1['old, 3 visible']:>12.2f}"
          f"{t1['new, mask 1 hidden']:>13.2f}"
          f"{t1['new, mask 1 hidden'] / t1['old, 3 visible']:>7.2f}x")
    print(f"{'N = 1000, m = 4 (µs per frame)':<{w}}{tn['old'] / n:>12.3f}{tn['new'] / n:>13.3f}"
          f"{tn['new'] / tn['old']:>7.2f}x   (target <= 1x; baseline: stacked SVD)")
    print(f"{'  with a mask, 5 % of frames one hidden':<{w}}{'':>12}{tn['new, mask'] / n:>13.3f}"
          "   (the baseline has no masked path)")
    print()
    print(f"{'fit_rigid, one frame, validating (µs)':<{w}}{t1['fit_rigid']:>25.2f}")
    print(f"{'quaternions_from_rotations, N = 1 (µs)':<{w}}"
          f"{t1['quaternions_from_rotations']:>25.2f}")
    print(f"{'quaternions_from_rotations, N = 1000 (µs/frame)':<{w}}"
          f"{tn['quaternions_from_rotations'] / n:>25.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

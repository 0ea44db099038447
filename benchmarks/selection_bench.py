"""Benchmark: marker selection on the default 50-sentence session.

Compares, in one run and on the same A (3T x 57, T ≈ 10,800 frames):

1. scipy ``qr(A, pivoting=True)`` (LAPACK dgeqp3 on the full 3T x n A)
   against the project's CPQR selection (n x n factor R of A by CholQR2 or
   TSQR, then dgeqp3 on R). Target: >= 5x faster, identical pivots.
2. FSSR at k = 10 on R. Target: < 50 ms.
3. Peak memory of each path: tracemalloc peak of Python/numpy allocations,
   and the process's ru_maxrss.
4. With the session folder: the certified best 10 markers of session a
   (or the certified gap at the 60 s budget) and the heuristics' ratios to
   it; with ``--commands`` also ``facestream compare`` against
   ``benchmarks/compare_baseline.py`` (both in
   ``benchmarks/selection_bench_optimal.py``; ``benchmarks/commands_bench.py``
   times compare with the other whole commands).
5. CPQR against scipy at 50k, 1M and 3M rows, and the streaming calibrate's
   peak memory on a generated 1,000-file corpus
   (``benchmarks/selection_bench_scale.py``).

The peer is PySensors, whose default QR path forms an m x m Q; on a
32,400-row A that is 32,400² x 8 B ≈ 8.4 GB and runs out of memory. It is
not installed here; the figure quoted is that arithmetic.

Run: ``.venv/bin/python benchmarks/selection_bench.py [data/synth/a] [--commands]``.
Without the session folder a synthetic A of the same size is used.
Prints measured figures side by side, with ratios; no pass/fail.
"""

from __future__ import annotations

import resource
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.selection import fssr, select, triangular_factor


def load_matrix(folder: Path | None) -> tuple[np.ndarray, str]:
    if folder is not None and folder.is_dir():
        try:
            from facestream.calibration.layout import default_layout
            from facestream.calibration.matrix import build_displacement_matrix
            from facestream.calibration.recordings import estimate_rest_pose, load_session

            recs = load_session(folder, default_layout())
            rest = estimate_rest_pose(recs)
            a = build_displacement_matrix(recs, rest).matrix_mm
            return a, f"{folder} ({len(recs)} sentences)"
        except ImportError as exc:
            print(f"note: cannot load {folder} ({exc}); using a synthetic A", file=sys.stderr)
    rng = np.random.default_rng(0)
    m, n = 32_400, 57
    a = rng.normal(size=(m, 14)) @ rng.normal(size=(14, n)) * 5 + 0.2 * rng.normal(size=(m, n))
    return a, "synthetic A (rank-14 signal + noise)"


def timed(fn: Callable[[], Any], repeat: int = 7) -> tuple[float, Any]:
    out = fn()  # warm-up (BLAS threads, page faults)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def peak_bytes(fn: Callable[[], Any]) -> int:
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    folder = Path(args[0]) if args else Path("data/synth/a")
    a, what = load_matrix(folder)
    m, n = a.shape
    k = 10
    print(f"A: {m} x {n} from {what}; A itself is {a.nbytes / 1e6:.1f} MB")

    def scipy_full() -> np.ndarray:
        return np.asarray(sla.qr(a, mode="r", pivoting=True)[1])

    def project_cpqr() -> np.ndarray:
        return np.asarray(select("cpqr", triangular_factor(a), n).indices)

    def project_fssr() -> list[int]:
        return fssr(r, k)[0]

    t_full, piv_full = timed(scipy_full, 5)
    t_proj, piv_proj = timed(project_cpqr, 7)
    r = triangular_factor(a)
    t_factor, _ = timed(lambda: triangular_factor(a), 7)
    t_sel, _ = timed(lambda: select("cpqr", r, n), 7)
    t_fssr, s_fssr = timed(project_fssr, 7)
    same = bool(np.array_equal(piv_full, piv_proj))
    first_diff = "none" if same else int(np.argmax(piv_full != piv_proj))

    mem_full = peak_bytes(scipy_full)
    mem_proj = peak_bytes(project_cpqr)
    mem_fssr = peak_bytes(project_fssr)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    w = 44
    print()
    print(f"{'':<{w}}{'scipy dgeqp3 on A':>20}{'project':>14}{'ratio':>9}")
    print(f"{'CPQR, all pivots (s)':<{w}}{t_full:>20.4f}{t_proj:>14.4f}{t_full / t_proj:>8.1f}x"
          "   (target >= 5x)")
    print(f"{'  of which factor R of A (s)':<{w}}{'':>20}{t_factor:>14.4f}")
    print(f"{'  of which dgeqp3 on the 57x57 R (s)':<{w}}{'':>20}{t_sel:>14.5f}")
    print(f"{'pivots identical (all ' + str(n) + ')':<{w}}{'':>20}{str(same):>14}"
          f"   first difference at: {first_diff}")
    print(f"{'first 10 pivots (layout ids)':<{w}}{str((piv_full[:10] + 1).tolist())}")
    print(f"{'peak traced memory (MB)':<{w}}{mem_full / 1e6:>20.1f}{mem_proj / 1e6:>14.1f}"
          f"{mem_full / max(mem_proj, 1):>8.1f}x")
    print()
    print(f"{'FSSR k=10 on R (ms)':<{w}}{'':>20}{t_fssr * 1e3:>14.2f}   (target < 50 ms)")
    print(f"{'  FSSR + factor R of A (ms)':<{w}}{'':>20}{(t_fssr + t_factor) * 1e3:>14.2f}")
    print(f"{'  FSSR peak traced memory (MB)':<{w}}{'':>20}{mem_fssr / 1e6:>14.3f}")
    print(f"{'  FSSR subset (layout ids)':<{w}}{str(sorted(i + 1 for i in s_fssr))}")
    print()
    q_gb = m * m * 8 / 1e9
    print(f"process peak RSS (ru_maxrss): {rss_mb:.0f} MB")
    print(f"peer: PySensors' default QR path forms an {m} x {m} Q = {q_gb:.1f} GB of float64 "
          "(out of memory on this A); not installed, figure is that arithmetic")
    if folder.is_dir():
        # The certified optimum at k = 10 and compare's wall time: selection_bench_optimal.py.
        from selection_bench_optimal import command_figures, optimal_figures, training_factor

        print()
        optimal_figures(training_factor(folder))
        if "--commands" in sys.argv and folder.with_name("b").is_dir():
            # Also in benchmarks/commands_bench.py, with the other whole commands.
            print()
            command_figures(folder, folder.with_name("b"))
    # CPQR at 50k, 1M and 3M rows; the streaming calibrate's memory on 1,000 files.
    from selection_bench_scale import main as scale_figures

    print()
    scale_figures([])
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: the selection pipeline at scale (part of ``selection_bench.py``).

Two figures, each beside its baseline in the same run:

1. CPQR against scipy's ``qr(A, pivoting=True)`` (LAPACK dgeqp3 on all of A)
   at 50k, 1M and 3M rows of a synthetic face-like A (rank-14 signal plus
   noise, 57 columns): the project factors R of A in row blocks (the Gram
   pass) and pivots the 57 x 57 R. Pivots must be identical. The Gram pass
   itself is timed three ways: numpy's ``A.T @ A`` on one buffer (numpy hands
   that to BLAS dsyrk, one triangle), ``scipy.linalg.blas.dsyrk``, and a
   dgemm on two buffers (both triangles).
2. The streaming calibrate (:mod:`facestream.calibration.gram_session`, what
   ``calibrate --stream`` runs) on a corpus of synthetic sentence files
   generated in a temporary folder (default 1,000 files, about 350k
   frames): peak memory of the process (traced numpy allocations and
   ru_maxrss) and of the worker processes, at a tenth of the corpus and at
   all of it, beside the in-memory path on the tenth and the size A itself
   would have; then ``facestream calibrate --stream`` itself on all files,
   its own peak RSS and its workers'.

Run: ``.venv/bin/python benchmarks/selection_bench_scale.py [--files N] [--rows R,R,R]``.
Prints figures; no pass/fail. The corpus is deleted afterwards.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
from scipy.linalg.blas import dsyrk

N_MARKERS = 57
# The spline fill: the default per-file gap model (recording_fill) costs ~1 s a
# file here, the same in both paths, and is not what is measured.
LOAD = {"gap_fill": "spline"}


def _best(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    out = fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _face_like(m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.empty((m, N_MARKERS))
    mix = rng.normal(size=(14, N_MARKERS)) * 5
    for start in range(0, m, 1 << 18):  # built in blocks: no second m x n temporary
        stop = min(m, start + (1 << 18))
        a[start:stop] = rng.normal(size=(stop - start, 14)) @ mix
        a[start:stop] += 0.2 * rng.normal(size=(stop - start, N_MARKERS))
    return a


def _one_size(m: int, w: int) -> str:
    from facestream.calibration.selection import select, triangular_factor

    a = _face_like(m)
    b = a.copy()  # a second buffer: A.T @ B cannot use syrk
    rep = 3 if m <= 100_000 else 2  # best of 2 at least: a shared machine's spikes
    t_scipy, piv = _best(lambda: sla.qr(a, mode="r", pivoting=True)[1], rep)
    t_proj, sel = _best(lambda: select("cpqr", triangular_factor(a), N_MARKERS).indices, rep)
    same = tuple(int(i) for i in piv) == tuple(sel)
    t_syrk_np, _ = _best(lambda: a.T @ a, rep + 1)
    t_syrk_sp, _ = _best(lambda: dsyrk(1.0, a.T, trans=0), rep + 1)
    t_gemm, _ = _best(lambda: a.T @ b, rep + 1)
    gflops = m * N_MARKERS * (N_MARKERS + 1) / t_syrk_np / 1e9  # one triangle
    return (
        f"{m:>{w},}{t_scipy:>{w}.4f}{t_proj:>{w}.4f}{t_scipy / t_proj:>7.1f}x"
        f"{'same' if same else 'DIFFER':>10}{t_syrk_np:>{w}.4f}{t_syrk_sp:>{w}.4f}"
        f"{t_gemm:>{w}.4f}{gflops:>9.1f}"
    )


def cpqr_scaling(rows: Sequence[int] = (50_000, 1_000_000, 3_000_000)) -> None:
    """Print CPQR against scipy's dgeqp3, and the Gram pass three ways, per row count."""
    w = 12
    print("CPQR of A (m x 57), project (R by the Gram pass, then dgeqp3 on R) against scipy")
    print(
        f"{'rows':>{w}}{'scipy (s)':>{w}}{'project (s)':>{w}}{'ratio':>8}{'pivots':>10}"
        f"{'A.T@A (s)':>{w}}{'dsyrk (s)':>{w}}{'dgemm (s)':>{w}}{'GFlop/s':>9}"
    )
    for m in rows:
        print(_one_size(m, w))
    print(
        "  A.T@A: numpy on one buffer (BLAS dsyrk inside numpy); dsyrk: scipy.linalg.blas "
        "(scipy's own OpenBLAS); dgemm: A.T @ B, two buffers, both triangles"
    )


def _rss_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024


def _workers_peak_mb(exclude: int = 0) -> float:
    """Largest VmHWM (peak RSS) among this process's descendants (the pool's workers).

    They are children of the forkserver, not of this process, so
    RUSAGE_CHILDREN does not see them; /proc does (Linux).
    """
    parent: dict[int, int] = {}
    hwm: dict[int, float] = {}
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(
                line.split(":", 1) for line in status.read_text().splitlines() if ":" in line
            )
        except OSError:
            continue
        pid = int(status.parent.name)
        parent[pid] = int(fields.get("PPid", "0").strip() or 0)
        hwm[pid] = float(fields.get("VmHWM", "0 kB").split()[0]) / 1024
    me = os.getpid()
    best = 0.0
    for pid in parent:
        p, seen = parent.get(pid, 0), 0
        while p and p != me and seen < 64:
            p, seen = parent.get(p, 0), seen + 1
        if p == me and pid not in (me, exclude):
            best = max(best, hwm.get(pid, 0.0))
    return best


def _stream_fit(files: Sequence[Path]) -> tuple[float, int, int, float, Any]:
    """Streaming calibrate, as ``calibrate --stream`` runs it: stream_session, then fit.

    Returns seconds, traced peak bytes, frames, the workers' peak RSS (MB), the estimator.
    """
    import threading

    from facestream.calibration.gram_session import stream_session
    from facestream.calibration.layout import default_layout
    from facestream.calibration.regions import KinematicRegions

    layout = default_layout()
    peak_workers = [0.0]
    done = threading.Event()

    def watch() -> None:  # the workers' peak RSS, sampled while they run
        while not done.wait(0.5):
            peak_workers[0] = max(peak_workers[0], _workers_peak_mb())

    watcher = threading.Thread(target=watch, daemon=True)
    tracemalloc.start()
    t0 = time.perf_counter()
    watcher.start()
    s = stream_session(files, [], layout, load_kwargs=LOAD)
    done.set()
    watcher.join()
    est = KinematicRegions(k=10).fit(
        s.train, rest_positions_mm=s.rest_positions_mm, marker_ids=layout.ids
    )
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return elapsed, peak, s.train.n_frames_used, peak_workers[0], est


def _command_stream(folder: Path, n_files: int) -> tuple[float, float, float]:
    """``facestream calibrate --stream`` on all files, a fresh process.

    Returns seconds, its own peak RSS and the largest peak RSS among its
    descendants (the forkserver and the workers), MB, both VmHWM sampled from
    /proc while it runs (wait4's ru_maxrss would include the pages the child
    shared with this large process before its exec).
    """
    exe = Path(sys.executable).with_name("facestream")
    with tempfile.TemporaryDirectory(prefix="facestream_model_") as out:
        cmd = [str(exe), "calibrate", str(folder), "--stream", "--train", f"1-{n_files}",
               "--heldout", "none", "--k", "10", "--mesh", "none", "--quiet", "--gap-fill",
               "spline", "--out", str(Path(out) / "m.npz")]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        workers = own = 0.0
        while proc.poll() is None:
            workers = max(workers, _workers_peak_mb(exclude=proc.pid))
            own = max(own, _hwm_mb(proc.pid))
            time.sleep(0.5)
        elapsed = time.perf_counter() - t0
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
    return elapsed, own, workers


def _hwm_mb(pid: int) -> float:
    """VmHWM (peak RSS since exec) of one live process, MB; 0 once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _in_memory_fit(files: Sequence[Path]) -> tuple[float, int, Any]:
    """The in-memory path on the same files: load all, stack A, fit. (s, traced peak, est)."""
    from facestream.calibration.layout import default_layout
    from facestream.calibration.recordings import estimate_rest_pose, load_recording
    from facestream.calibration.regions import KinematicRegions

    layout = default_layout()
    tracemalloc.start()
    t0 = time.perf_counter()
    recs = [load_recording(p, layout, **LOAD) for p in files]
    rest = estimate_rest_pose(recs)
    est = KinematicRegions(k=10).fit(recs, rest_positions_mm=rest, marker_ids=layout.ids)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return elapsed, peak, est


def streaming_memory(n_files: int = 1000) -> None:
    """Print the streaming calibrate's peak memory on a generated corpus of ``n_files``."""
    from facestream.calibration.recordings import sentence_files
    from facestream.calibration.synth import write_sessions

    with tempfile.TemporaryDirectory(prefix="facestream_corpus_") as tmp:
        t0 = time.perf_counter()
        write_sessions(tmp, seed=11, sessions=("corpus",), n_sentences=n_files)
        files = sentence_files(Path(tmp) / "corpus")
        t_gen = time.perf_counter() - t0
        print()
        print(
            f"streaming calibrate on {len(files)} generated sentence files "
            f"(generated in {t_gen:.0f} s, deleted afterwards)"
        )
        tenth = files[: max(1, len(files) // 10)]
        rows = []
        for part in (tenth, files):
            t, peak, frames, workers_mb, est = _stream_fit(part)
            a_mb = 3 * frames * N_MARKERS * 8 / 1e6
            rows.append(
                (f"streaming, {len(part)} files", frames, t, peak / 1e6, workers_mb, a_mb, est)
            )
        t_mem, peak_mem, est_mem = _in_memory_fit(tenth)
        frames_tenth = rows[0][1]
        rows.insert(
            1,
            (
                f"in memory, {len(tenth)} files",
                frames_tenth,
                t_mem,
                peak_mem / 1e6,
                float("nan"),
                3 * frames_tenth * N_MARKERS * 8 / 1e6,
                est_mem,
            ),
        )
        print(
            f"{'':<26}{'frames':>10}{'time (s)':>10}{'traced peak (MB)':>18}"
            f"{'worker peak RSS (MB)':>22}{'A is (MB)':>11}"
        )
        for what, frames, t, peak_mb, w_mb, a_mb, _ in rows:
            print(f"{what:<26}{frames:>10,}{t:>10.1f}{peak_mb:>18.1f}{w_mb:>22.0f}{a_mb:>11.1f}")
        same = rows[0][-1].selected_ids_ == est_mem.selected_ids_
        print(f"  same selection streaming and in memory ({len(tenth)} files): {same}")
        print(f"  selected on all files (k=10, layout ids): {list(rows[-1][-1].selected_ids_)}")
        print(
            f"  this process's peak RSS (ru_maxrss) {_rss_mb(resource.RUSAGE_SELF):.0f} MB, "
            "including the CPQR runs above; traced peak = numpy/Python allocations of the "
            "calibrate: one window of results plus the opening frames of at most 64 files "
            "(the rest pose's sample), whatever the corpus size"
        )
        t_cmd, own_mb, desc_mb = _command_stream(Path(tmp) / "corpus", len(files))
        print(
            f"  facestream calibrate --stream on all {len(files)} files (a fresh process): "
            f"{t_cmd:.1f} s, its peak RSS {own_mb:.0f} MB (interpreter and imports included), "
            f"largest worker peak RSS {desc_mb:.0f} MB; A would be {rows[-1][5]:.0f} MB"
        )


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--files", type=int, default=1000, help="corpus size (sentence files)")
    p.add_argument("--rows", default="50000,1000000,3000000", help="row counts for CPQR")
    args = p.parse_args(argv)
    cpqr_scaling([int(r) for r in args.rows.split(",") if r])
    if args.files > 0:
        streaming_memory(args.files)
    return 0


if __name__ == "__main__":
    sys.exit(main())

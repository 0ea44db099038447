"""Benchmark: whole commands beside the straightforward script, in the same run.

Wall times of fresh processes, as a user sees them (interpreter start and
imports included):

* ``facestream --help``. Target < 0.15 s.
* ``facestream calibrate SESSION --k 10`` (model file, JSON report, dense
  mesh, error-against-k curve) against ``benchmarks/calibrate_baseline.py
  SESSION`` (load, scipy's pivoted QR on A, least-squares coefficients,
  held-out RMS). Target: calibrate <= 1.2x the baseline. The two must select
  the same markers with the same held-out RMS; the bench says whether they do.
* ``facestream calibrate --mesh none``, to show what the mesh costs, and
  ``facestream calibrate --stream`` (files reduced to AᵀA in worker processes).
* ``facestream compare SESSION SESSION_b`` against ``benchmarks/compare_baseline.py``
  (the same selections as a plain script), when the session's sibling ``b``
  exists. Target: compare <= 1.2x the baseline.

The runs are interleaved (baseline, command, baseline, ...) so that a change
in the machine's load hits both; medians are printed, with the spread.

Run: ``.venv/bin/python benchmarks/commands_bench.py [data/synth/a] [--repeat 3]``.
Prints figures; no pass/fail.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

HERE = Path(__file__).resolve().parent
# The installed console script, as a user runs it (else the module).
_SCRIPT = Path(sys.executable).with_name("facestream")
FACESTREAM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "facestream.service"]


def _wall(cmd: Sequence[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def _line(what: str, times: Sequence[float], ref: float | None = None, note: str = "") -> str:
    med = statistics.median(times)
    ratio = f"{med / ref:>7.2f}x" if ref else " " * 8
    return (f"{what:<44}{med:>9.3f}{min(times):>9.3f}{max(times):>9.3f}{ratio}  {note}").rstrip()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="whole commands beside their baselines")
    p.add_argument("session", nargs="?", default="data/synth/a", help="session folder")
    p.add_argument("--repeat", type=int, default=3, help="runs of each command")
    p.add_argument("--no-compare", dest="compare", action="store_false",
                   help="leave out facestream compare (timed beside compare_baseline.py)")
    args = p.parse_args(argv)
    session = Path(args.session)
    if not session.is_dir():
        print(f"no session folder {session} (run: facestream synth --out data/synth)")
        return 1
    with tempfile.TemporaryDirectory(prefix="facestream_bench_") as tmp_name:
        tmp = Path(tmp_name)
        calibrate = [
            *FACESTREAM,
            "calibrate",
            str(session),
            "--k",
            "10",
            "--quiet",
            "--out",
            str(tmp / "m.npz"),
            "--json",
            str(tmp / "c.json"),
            "--force",  # every run after the first overwrites the model
        ]
        no_mesh = [*calibrate, "--mesh", "none"]
        c_json = str(tmp / "c.json")
        # --stream fits a gap model per file (seconds each; the in-memory path fits one
        # per session), so the streamed row fills by spline; docs/calibration.md.
        streamed = [str(tmp / "s.json") if x == c_json else x for x in calibrate] + [
            "--stream", "--gap-fill", "spline"]
        baseline = [
            sys.executable,
            str(HERE / "calibrate_baseline.py"),
            str(session),
            "--k",
            "10",
            "--json",
            str(tmp / "b.json"),
        ]
        helps = [_wall([*FACESTREAM, "--help"]) for _ in range(7)]
        t_base: list[float] = []
        t_cal: list[float] = []
        t_nomesh: list[float] = []
        t_stream: list[float] = []
        for _ in range(args.repeat):
            t_base.append(_wall(baseline))
            t_cal.append(_wall(calibrate))
            t_nomesh.append(_wall(no_mesh))
            t_stream.append(_wall(streamed))
        rep = json.loads((tmp / "c.json").read_text())
        srep = json.loads((tmp / "s.json").read_text())
        base = json.loads((tmp / "b.json").read_text())
    ref = statistics.median(t_base)
    print(f"whole commands, {args.repeat} runs each, interleaved, session {session}")
    print(f"{'':<44}{'median':>9}{'min':>9}{'max':>9}{'ratio':>8}")
    print(_line("facestream --help (s)", helps, note="target < 0.15 s"))
    print(_line("calibrate_baseline.py (s)", t_base))
    print(_line("facestream calibrate --k 10 (s)", t_cal, ref, "target <= 1.2x"))
    print(_line("facestream calibrate --k 10 --mesh none (s)", t_nomesh, ref))
    print(_line("facestream calibrate --stream --gap-fill spline", t_stream, ref))
    same_sel = rep["selected_ids"] == base["selected_ids"]
    d_rms = abs(rep["heldout_rms_mm"] - base["heldout_rms_mm"])
    print(
        f"same selected markers: {same_sel} ({rep['selected_ids']}); held-out RMS "
        f"{rep['heldout_rms_mm']:.6f} mm against {base['heldout_rms_mm']:.6f} mm "
        f"(difference {d_rms:.1e} mm)"
    )
    print(
        f"--stream: selected {srep['selected_ids']}, held-out RMS {srep['heldout_rms_mm']:.6f} mm "
        "(each file aligned on its own, gaps filled by spline)"
    )
    b = session.with_name("b")
    if b.is_dir() and args.compare:
        # compare beside benchmarks/compare_baseline.py, interleaved (selection_bench_optimal).
        from selection_bench_optimal import command_figures

        print()
        command_figures(session, b, repeat=args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())

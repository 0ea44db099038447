"""Selection benchmark, part two: the certified optimum and ``facestream compare``.

Printed by ``benchmarks/selection_bench.py`` (or run alone:
``.venv/bin/python benchmarks/selection_bench_optimal.py [data/synth/a data/synth/b]``):

1. The certified best 10 markers of session a (sentences 1-30), residual
   objective, within the default 60 s budget: the subset and its time, or the
   certified gap when the budget runs out; the σ_k search beside it (which
   says up front when its bound cannot close). Then every heuristic's
   residual ratio and σ_k ratio to the certified best (to the certified
   upper bound where the σ_k search did not close).
2. The wall time of ``facestream compare`` against the straightforward
   script ``benchmarks/compare_baseline.py`` doing the same selections, both
   as fresh processes in the same run, interleaved (target <= 1.2x): the heuristics
   alone (compare also decides up front not to run the exhaustive search),
   and with the certified selector at a short budget.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HEURISTICS = ("cpqr", "fssr", "forward", "backward", "gks", "srrqr")


def training_factor(folder: Path) -> Any:
    """R of session ``folder``'s training sentences (1-30), as compare builds it."""
    from facestream.calibration.layout import default_layout
    from facestream.calibration.matrix import build_displacement_matrix, split_sentences
    from facestream.calibration.recordings import estimate_rest_pose, load_session
    from facestream.calibration.selection import triangular_factor

    recs = load_session(
        folder,
        default_layout(),
        head_marker_names=["FH_R", "FH_C", "FH_L", "NBR"],
        head_alignment="auto",
    )
    train, _, _, _ = split_sentences(recs, "1-30", "31-50", clip=True)
    return triangular_factor(build_displacement_matrix(train, estimate_rest_pose(train)).matrix_mm)


def optimal_figures(r: Any, k: int = 10, budget_s: float = 60.0) -> None:
    from facestream.calibration.selection import select

    res = select("optimal", r, k, budget_s=budget_s)
    sig = select("optimal", r, k, objective="sigma", budget_s=budget_s)
    d, ds = res.details, sig.details
    ids = sorted(i + 1 for i in res.indices)
    print(f"certified best {k} markers, residual objective, budget {budget_s:g} s:")
    if d["certified"]:
        print(
            f"  certified optimum {d['optimum']:.2f} mm in {d['time_s']:.1f} s "
            f"({d['nodes']} nodes): {ids}"
        )
    else:
        print(
            f"  not certified within {budget_s:g} s: best {d['optimum']:.2f} mm, certified "
            f"bound {d['bound']:.2f} mm, gap {100 * d['gap']:.2f} % ({d['nodes']} nodes): {ids}"
        )
    state = "certified" if ds["certified"] else f"gap {100 * ds['gap']:.1f} %"
    print(
        f"  sigma_k search: best {ds['optimum']:.2f} mm, bound {ds['bound']:.2f} mm, {state}, "
        f"{ds['time_s']:.1f} s{' (' + ds['reason'] + ')' if ds.get('reason') else ''}"
    )
    sig_best = ds["optimum"] if ds["certified"] else ds["bound"]
    sig_word = "best" if ds["certified"] else "bound"
    print(
        f"  {'method':<10}{'residual mm':>12}{'res/opt':>9}{'sigma_k':>9}"
        f"{'sig/' + sig_word:>10}{'ms':>9}"
    )
    for m in (*HEURISTICS, "optimal"):
        h = res if m == "optimal" else select(m, r, k)
        print(
            f"  {m:<10}{h.residual_fro:>12.2f}{h.residual_fro / d['optimum']:>9.4f}"
            f"{h.sigma_k:>9.2f}{h.sigma_k / sig_best:>10.4f}{1e3 * h.time_s:>9.1f}"
        )


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def command_figures(
    session_a: Path, session_b: Path, budget_s: float = 5.0, repeat: int = 3
) -> None:
    exe = str(Path(sys.executable).with_name("facestream"))
    py = sys.executable
    base = str(Path(__file__).with_name("compare_baseline.py"))
    rows = [
        (
            "heuristics (+ exhaustive decided up front)",
            [
                exe,
                "compare",
                str(session_a),
                str(session_b),
                "--quiet",
                "--bootstrap",  # the baseline script has no bootstrap
                "0",
                "--methods",
                ",".join((*HEURISTICS, "exhaustive")),
            ],
            [py, base, str(session_a), str(session_b), "--methods", ",".join(HEURISTICS)],
        ),
        (
            f"with optimal, budget {budget_s:g} s",
            [
                exe,
                "compare",
                str(session_a),
                str(session_b),
                "--quiet",
                "--bootstrap",
                "0",
                "--budget-s",
                str(budget_s),
                "--methods",
                ",".join((*HEURISTICS, "exhaustive", "optimal")),
            ],
            [
                py,
                base,
                str(session_a),
                str(session_b),
                "--budget-s",
                str(budget_s),
                "--methods",
                ",".join((*HEURISTICS, "optimal")),
            ],
        ),
        (
            "heuristics, compare's default --bootstrap 200",
            [exe, "compare", str(session_a), str(session_b), "--quiet", "--methods",
             ",".join((*HEURISTICS, "exhaustive"))],
            [py, base, str(session_a), str(session_b), "--methods", ",".join(HEURISTICS)],
        ),
    ]
    print(
        "whole command: facestream compare against benchmarks/compare_baseline.py "
        f"(fresh processes, interleaved, median of {repeat})"
    )
    print(f"  {'':<44}{'compare s':>10}{'baseline s':>11}{'ratio':>8}")
    for label, cmd, ref in rows:
        t_cmd: list[float] = []
        t_ref: list[float] = []
        for _ in range(repeat):  # interleaved: a change in the machine's load hits both
            t_ref.append(_wall(ref))
            t_cmd.append(_wall(cmd))
        mc, mr = statistics.median(t_cmd), statistics.median(t_ref)
        note = "(target <= 1.2x)" if "bootstrap" not in label else "(the baseline has no bootstrap)"
        print(f"  {label:<44}{mc:>10.2f}{mr:>11.2f}{mc / mr:>7.2f}x   {note}")


def main() -> int:
    a = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("data/synth/a")
    b = Path(sys.argv[2]) if len(sys.argv) > 2 else a.with_name("b")
    if not a.is_dir():
        print(f"no session folder {a}; nothing to measure", file=sys.stderr)
        return 1
    np.set_printoptions(linewidth=120)
    optimal_figures(training_factor(a))
    print()
    if b.is_dir():
        command_figures(a, b)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The straightforward script that ``facestream compare`` is measured against.

It does compare's work on two sessions with the library calls alone, and
nothing else: load each session (default loader options: head alignment on
FH_R, FH_C, FH_L, NBR in auto mode), split sentences 1-30 / 31-50, estimate
the rest pose, build the training and held-out matrices and their factors,
run the same selectors at k = 10 (the certified ``optimal`` one included,
with the same budget), score the held-out error, and compare the selections
between sessions. The exhaustive search is not run: at k = 10 it cannot
close, which compare now also decides up front.

Run: ``.venv/bin/python benchmarks/compare_baseline.py SESSION_A SESSION_B
[--methods M,...] [--budget-s S]``; prints its wall time. It is imported by
``benchmarks/selection_bench.py``, which times it beside the command.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

DEFAULT_METHODS = "cpqr,fssr,forward,backward,gks,srrqr,optimal"


def run(
    session_a: str, session_b: str, methods: list[str], budget_s: float, k: int = 10
) -> dict[str, Any]:
    """Compare's selections on both sessions; returns {method: {session: indices}}."""
    from facestream.calibration.layout import default_layout
    from facestream.calibration.matrix import build_displacement_matrix, split_sentences
    from facestream.calibration.recordings import estimate_rest_pose, load_session
    from facestream.calibration.regions_coefficients import fit_coefficients, rms_errors
    from facestream.calibration.selection import residual_fro, select, triangular_factor
    from facestream.calibration.stability import compare_selections

    layout = default_layout()
    fac = {}
    for name, path in (("a", session_a), ("b", session_b)):
        recs = load_session(
            path, layout, head_marker_names=["FH_R", "FH_C", "FH_L", "NBR"], head_alignment="auto"
        )
        train, held, _, _ = split_sentences(recs, "1-30", "31-50", clip=True)
        rest = estimate_rest_pose(train)
        dm = build_displacement_matrix(train, rest)
        dh = build_displacement_matrix(held, rest) if held else None
        fac[name] = (
            triangular_factor(dm.matrix_mm),
            None if dh is None else triangular_factor(dh.matrix_mm),
            0 if dh is None else dh.n_frames_used,
        )
    out: dict[str, Any] = {}
    for m in methods:
        params: dict[str, Any] = {"budget_s": budget_s} if m == "optimal" else {}
        out[m] = {}
        for name, (r, rh, nh) in fac.items():
            s = list(select(m, r, k, **params).indices)
            if m == "optimal":  # compare's sigma search beside it
                select("optimal", r, k, objective="sigma", budget_s=budget_s)
            if rh is not None:
                rms_errors(rh, nh, s, fit_coefficients(r, s))
            out[m][name] = s
    best_b = min(residual_fro(fac["b"][0], out[m]["b"]) for m in methods)
    for m in methods:
        compare_selections(
            out[m]["a"],
            out[m]["b"],
            r_a=fac["a"][0],
            r_b=fac["b"][0],
            positions_mm=layout.rest_positions_mm,
            best_residual_b=best_b,
        )
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("session_a")
    p.add_argument("session_b")
    p.add_argument("--methods", default=DEFAULT_METHODS)
    p.add_argument("--budget-s", type=float, default=60.0)
    a = p.parse_args()
    t0 = time.perf_counter()
    run(a.session_a, a.session_b, [m for m in a.methods.split(",") if m], a.budget_s)
    print(f"baseline compare: {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
